//! `mpirun -np 2 so2-madt train ...` (the `mpi` feature, OpenMPI from scripts/setup-mpi.sh):
//! two ranks with half the batch each train the weights one process trains with all of it,
//! a checkpoint of either resumes in the other, and a rank that fails or is killed ends the
//! whole run with its checkpoint intact.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use candle_core::{Device, Tensor};

/// The binary under `mpirun -np ranks` (`ranks = 1`: the binary alone), from the test's
/// temporary directory.
fn run(ranks: usize, args: &[&str]) -> Output {
    command(ranks, args).output().expect("the command starts")
}

fn command(ranks: usize, args: &[&str]) -> Command {
    let bin = env!("CARGO_BIN_EXE_so2-madt");
    let mut c = if ranks == 1 {
        Command::new(bin)
    } else {
        let mut c = Command::new("mpirun");
        c.args(["-np", &ranks.to_string(), "--oversubscribe", bin]);
        c
    };
    c.args(args)
        // OpenMPI refuses root unless told (CI machines and containers run as root).
        .env("OMPI_ALLOW_RUN_AS_ROOT", "1")
        .env("OMPI_ALLOW_RUN_AS_ROOT_CONFIRM", "1")
        .env("RAYON_NUM_THREADS", "1");
    c
}

fn ok(out: &Output) -> String {
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "the command failed: {err}");
    err
}

/// Every tensor of every weights file of the checkpoint in `dir`, by file and name.
fn weights(dir: &Path) -> Vec<(String, Tensor)> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "safetensors"))
        .filter(|p| !p.to_string_lossy().contains("optimizer"))
        .collect();
    files.sort();
    assert!(!files.is_empty(), "no weights in {}", dir.display());
    let mut out = Vec::new();
    for f in files {
        let mut tensors: Vec<_> = candle_core::safetensors::load(&f, &Device::Cpu)
            .unwrap()
            .into_iter()
            .collect();
        tensors.sort_by(|a, b| a.0.cmp(&b.0));
        let name = f.file_name().unwrap().to_string_lossy().into_owned();
        out.extend(tensors.into_iter().map(|(k, t)| (format!("{name}:{k}"), t)));
    }
    out
}

/// The largest difference between the weights of two checkpoints.
fn largest_difference(a: &Path, b: &Path) -> f32 {
    let (a, b) = (weights(a), weights(b));
    assert_eq!(a.len(), b.len());
    let mut worst = 0f32;
    for ((ka, ta), (kb, tb)) in a.iter().zip(&b) {
        assert_eq!(ka, kb);
        let d = (ta - tb).unwrap().abs().unwrap().flatten_all().unwrap();
        worst = worst.max(d.max(0).unwrap().to_scalar::<f32>().unwrap());
    }
    worst
}

/// A short run of `algo` on smac:3m, four environments of 20 steps, three minibatches, a
/// checkpoint every 160 env steps, into `out`.
fn train_args<'a>(algo: &'a str, out: &'a str, steps: &'a str, extra: &[&'a str]) -> Vec<String> {
    let mut args: Vec<String> = ["train", "--algo", algo, "--env", "smac:3m"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    for set in [
        "envs=4",
        "rollout_steps=20",
        "eval.every_steps=160",
        "eval.episodes=2",
        "ppo.minibatches=3",
    ]
    .iter()
    .chain(extra)
    {
        args.extend(["--set".into(), set.to_string()]);
    }
    args.extend(["--set".into(), format!("total_env_steps={steps}")]);
    args.extend(["--set".into(), format!("out=\"{out}\"")]);
    args
}

fn strs(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

/// Two ranks with two environments each train the weights one process trains with four:
/// MAPPO (minibatches of the whole batch split by rank), MAPPO-L with reward scaling and
/// observation statistics, rMAPPO's sequences, HAPPO's sequential update.
#[test]
fn two_ranks_train_the_weights_of_one_process() {
    let tmp = tempfile::tempdir().unwrap();
    let cases: [(&str, &[&str]); 4] = [
        ("mappo", &[]),
        (
            "mappo-l",
            &["ppo.reward_scaling=true", "ppo.normalise_observations=true"],
        ),
        ("rmappo", &["recurrent.chunk_length=5"]),
        ("happo", &[]),
    ];
    for (algo, extra) in cases {
        let dirs: Vec<String> = (1..=2)
            .map(|n| tmp.path().join(format!("{algo}-{n}")).display().to_string())
            .collect();
        for (ranks, dir) in [1, 2].into_iter().zip(&dirs) {
            ok(&run(ranks, &strs(&train_args(algo, dir, "320", extra))));
        }
        let [one, two] = [0, 1].map(|i| Path::new(&dirs[i]).join("checkpoint"));
        let d = largest_difference(&one, &two);
        assert!(d < 1e-5, "{algo}: the weights differ by {d}");
        // Not the same run by chance: a run of another seed is far from both.
        if algo == "mappo" {
            let other = tmp.path().join("other").display().to_string();
            let args = train_args(algo, &other, "320", &["seed=1"]);
            ok(&run(2, &strs(&args)));
            let far = largest_difference(&one, &Path::new(&other).join("checkpoint"));
            assert!(far > 1e-2, "another seed's weights are within {far}");
        }
        // Rank 0 alone wrote: one metrics file, each line once.
        let lines = |d: &str| std::fs::read_to_string(Path::new(d).join("metrics.jsonl")).unwrap();
        assert_eq!(
            lines(&dirs[0]).lines().count(),
            lines(&dirs[1]).lines().count()
        );
    }
}

/// The Decision Transformer's pre-training on two ranks (each batch of windows split, its
/// loss over the whole batch's counts, the APM weights normalised by the whole batch's mean,
/// the adaptive penalty's multipliers on the whole batch's predicted cost) trains the weights
/// of one process: with an odd batch, split 7 and 8, and with batches of one window, which
/// rank 0 takes part in without holding any.
#[test]
fn two_ranks_pretrain_the_weights_of_one_process() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data").display().to_string();
    let collect = [
        "collect",
        "--env",
        "smac:3m",
        "--policy",
        "heuristic",
        "--quality",
        "mixed",
        "--episodes",
        "24",
        "--seed",
        "5",
        "--envs",
        "4",
        "--out",
        &data,
    ];
    ok(&run(1, &collect));
    for batch in [15, 1] {
        let dirs: Vec<String> = (1..=2)
            .map(|n| {
                tmp.path()
                    .join(format!("pre-{batch}-{n}"))
                    .display()
                    .to_string()
            })
            .collect();
        for (ranks, dir) in [1, 2].into_iter().zip(&dirs) {
            let config = tmp.path().join(format!("pretrain-{batch}-{ranks}.toml"));
            std::fs::write(&config, pretrain_config(&data, dir, batch)).unwrap();
            let config = config.display().to_string();
            ok(&run(ranks, &["pretrain", "--config", &config]));
        }
        let [one, two] = [0, 1].map(|i| Path::new(&dirs[i]).join("checkpoint"));
        let d = largest_difference(&one, &two);
        assert!(d < 1e-5, "batch {batch}: the weights differ by {d}");
        let lines = |d: &str| std::fs::read_to_string(Path::new(d).join("metrics.jsonl")).unwrap();
        let last = |d: &str| -> serde_json::Value {
            serde_json::from_str(lines(d).lines().last().unwrap()).unwrap()
        };
        let (a, b) = (last(&dirs[0]), last(&dirs[1]));
        for key in ["loss", "action", "penalty"] {
            let (x, y) = (a[key].as_f64().unwrap(), b[key].as_f64().unwrap());
            assert!(
                (x - y).abs() < 1e-4 * x.abs().max(1.0),
                "{key}: {x} against {y}"
            );
        }
        assert_eq!(a["step"], b["step"]);
    }
}

/// tests/common/tiny-pretrain.toml with `batch` windows a step.
fn pretrain_config(data: &str, out: &str, batch: usize) -> String {
    include_str!("common/tiny-pretrain.toml")
        .replace("@DATASET@", data)
        .replace("@OUT@", out)
        .replace("@BATCH@", &batch.to_string())
}

/// A checkpoint holds the whole batch: a run of two ranks goes on in one process, and one
/// process's run in two, as the run of one process does.
#[test]
fn a_checkpoint_resumes_at_another_number_of_ranks() {
    let tmp = tempfile::tempdir().unwrap();
    let extra = ["recurrent.chunk_length=5", "ppo.reward_scaling=true"];
    let dir = |name: &str| tmp.path().join(name).display().to_string();
    let straight = dir("straight");
    ok(&run(
        1,
        &strs(&train_args("rmappo", &straight, "240", &extra)),
    ));
    for (first, then) in [(2, 1), (1, 2)] {
        let d = dir(&format!("{first}-{then}"));
        ok(&run(first, &strs(&train_args("rmappo", &d, "160", &extra))));
        let mut args = train_args("rmappo", &d, "240", &extra);
        args.push("--resume".into());
        ok(&run(then, &strs(&args)));
        let diff = largest_difference(
            &Path::new(&straight).join("checkpoint"),
            &Path::new(&d).join("checkpoint"),
        );
        assert!(
            diff < 1e-5,
            "{first} then {then} ranks: the weights differ by {diff}"
        );
    }
}

/// What does not split fails on every rank with a message, and the job ends.
#[test]
fn what_does_not_run_across_ranks_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("x").display().to_string();
    let three = run(3, &strs(&train_args("mappo", &out, "160", &[])));
    let err = String::from_utf8_lossy(&three.stderr);
    assert!(!three.status.success());
    assert!(err.contains("do not split into 3 equal shares"), "{err}");
    let qmix = run(
        2,
        &[
            "train",
            "--algo",
            "qmix",
            "--set",
            &format!("out=\"{out}\""),
        ],
    );
    let err = String::from_utf8_lossy(&qmix.stderr);
    assert!(!qmix.status.success());
    assert!(err.contains("this command runs in one process"), "{err}");
    let bc = run(
        2,
        &[
            "pretrain",
            "--algo",
            "bc",
            "--set",
            &format!("out=\"{out}\""),
        ],
    );
    assert!(!bc.status.success());
    assert!(!Path::new(&out).exists(), "a refused run wrote {out}");
}

/// The PIDs of the processes `mpirun` (process `parent`) started.
fn children(parent: u32) -> Vec<u32> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(entry.path().join("stat")) else {
            continue;
        };
        // `pid (comm) state ppid ...`: the fields after the command's closing parenthesis.
        let after = &stat[stat.rfind(')').unwrap_or(0) + 1..];
        if after.split_whitespace().nth(1) == Some(&parent.to_string()) {
            out.push(pid);
        }
    }
    out
}

/// Killing one rank ends the run (mpirun fails, naming the rank) and leaves a checkpoint the
/// whole group resumes from.
#[test]
fn a_killed_rank_ends_the_run_and_its_checkpoint_resumes() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("killed").display().to_string();
    let args = train_args("mappo", &out, "100000000", &[]);
    let job = command(2, &strs(&args))
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let state = Path::new(&out).join("checkpoint").join("mappo.json");
    let start = Instant::now();
    while !state.exists() {
        assert!(start.elapsed() < Duration::from_secs(120), "no checkpoint");
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_millis(300));
    let ranks = children(job.id());
    assert_eq!(ranks.len(), 2, "mpirun's children: {ranks:?}");
    let killed = Command::new("kill")
        .args(["-9", &ranks[1].to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    let ended = job.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&ended.stderr);
    assert!(!ended.status.success());
    assert!(err.contains("exited on signal 9"), "{err}");
    let saved: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&state).unwrap()).unwrap();
    let steps = saved["env_steps"].as_u64().unwrap();
    let further = (steps + 160).to_string();
    let mut resume = train_args("mappo", &out, &further, &[]);
    resume.extend(["--resume".into(), "--json".into()]);
    let resumed = run(2, &strs(&resume));
    ok(&resumed);
    let summary: serde_json::Value = serde_json::from_slice(&resumed.stdout).unwrap();
    assert_eq!(summary["env_steps"].as_u64(), Some(steps + 160));
}
