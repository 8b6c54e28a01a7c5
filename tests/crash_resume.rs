//! Crash safety: `collect`, `pretrain`, `finetune` and `train` (MAPPO-L, rMAPPO) killed with
//! SIGKILL at seeded random moments, several times a run, then resumed (`--resume`; `collect`
//! is run again), end with the files an uninterrupted run writes: the same dataset bytes, the
//! same checkpoint bytes and the same metrics lines (wall-clock fields aside).

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn root(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("so2-madt-crash-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// SplitMix64: the kill moments, the same every run of the test.
struct Moments(u64);

impl Moments {
    fn below(&mut self, n: u64) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        (z ^ (z >> 31)) % n.max(1)
    }
}

fn run(args: &[String]) -> Duration {
    let started = Instant::now();
    let out = Command::new(env!("CARGO_BIN_EXE_so2-madt"))
        .args(args)
        .output()
        .expect("the binary starts");
    assert!(
        out.status.success(),
        "so2-madt {}: {}",
        args.join(" "),
        String::from_utf8_lossy(&out.stderr)
    );
    started.elapsed()
}

/// When `dir`'s checkpoint was last written.
fn checkpointed(dir: &Path) -> Option<std::time::SystemTime> {
    std::fs::metadata(dir.join("checkpoint/manifest.json"))
        .and_then(|m| m.modified())
        .ok()
}

/// Starts `first` in `out`, kills it with SIGKILL, `kills` times, each restart with `again`;
/// then lets `again` finish. With `checkpoints`, the first kill comes at a moment drawn below
/// `full / 4` (`full`: the uninterrupted run's time), most likely before the first
/// checkpoint, and each later one a moment drawn below `full / 8` after the restart has
/// written a checkpoint of its own, so that the run gets on and the kills fall between any
/// two writes; without, at a moment drawn below `full / 2`. A restart may finish before its
/// kill (then it must have succeeded, and what follows has nothing left to do); a `collect`
/// killed after its manifest is not run again. Returns how many kills landed mid-run.
fn killed_and_resumed(
    first: &[String],
    again: &[String],
    full: Duration,
    kills: usize,
    (out, checkpoints): (&Path, bool),
    moments: &mut Moments,
) -> usize {
    // A `collect` killed after it wrote its manifest (last) has nothing to redo, and refuses
    // a directory that holds a dataset.
    let recorded = || !checkpoints && out.join("manifest.json").exists();
    let mut landed = 0;
    let mut args = first;
    for kill in 0..kills {
        if kill > 0 && recorded() {
            return landed;
        }
        let before = checkpointed(out);
        let mut child = Command::new(env!("CARGO_BIN_EXE_so2-madt"))
            .args(args)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("the binary starts");
        let window = match (checkpoints, kill) {
            (false, _) => full / 2,
            (true, 0) => full / 4,
            (true, _) => {
                while child.try_wait().unwrap().is_none() && checkpointed(out) == before {
                    std::thread::sleep(Duration::from_millis(1));
                }
                full / 8
            }
        };
        std::thread::sleep(Duration::from_micros(
            moments.below(window.as_micros() as u64),
        ));
        match child.try_wait().unwrap() {
            None => {
                child.kill().unwrap(); // SIGKILL
                child.wait().unwrap();
                landed += 1;
            }
            Some(status) => assert!(status.success(), "so2-madt {}: {status}", args.join(" ")),
        }
        args = again;
    }
    if !recorded() {
        run(again);
    }
    landed
}

/// Every file under `dir` with its bytes, by path relative to `dir`.
fn files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut all = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                stack.push(path);
            } else {
                let name = path.strip_prefix(dir).unwrap().display().to_string();
                all.push((name, std::fs::read(&path).unwrap()));
            }
        }
    }
    all.sort();
    all
}

/// The metrics lines without their wall-clock fields.
fn metrics(path: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            let map = v.as_object_mut().unwrap();
            map.retain(|k, _| !k.ends_with("_per_s") && k != "seconds");
            v
        })
        .collect()
}

fn strings(args: &[&str]) -> Vec<String> {
    args.iter().map(|s| (*s).to_owned()).collect()
}

fn assert_same(a: &[(String, Vec<u8>)], b: &[(String, Vec<u8>)], what: &str) {
    let names = |f: &[(String, Vec<u8>)]| f.iter().map(|(n, _)| n.clone()).collect::<Vec<_>>();
    assert_eq!(names(a), names(b), "{what}: the same files");
    for ((name, x), (_, y)) in a.iter().zip(b) {
        assert!(
            x == y,
            "{what}: {name} differs from the uninterrupted run's"
        );
    }
}

/// Runs `first` to the end in `out`, moves that aside, then runs it again in `out` killed
/// `kills` times and resumed with `again`; every file of the two must match, the metrics
/// lines but for their wall-clock fields.
fn stage(
    out: &Path,
    first: &[String],
    again: &[String],
    kills: usize,
    checkpoints: bool,
    moments: &mut Moments,
) {
    let full = run(first);
    let straight = out.with_extension("straight");
    std::fs::rename(out, &straight).unwrap();
    let landed = killed_and_resumed(first, again, full, kills, (out, checkpoints), moments);
    let (a, b) = (files(&straight), files(out));
    let what = out.file_name().unwrap().to_string_lossy().into_owned();
    let (metrics_a, metrics_b) = (straight.join("metrics.jsonl"), out.join("metrics.jsonl"));
    if metrics_a.exists() {
        let (a, b) = (metrics(&metrics_a), metrics(&metrics_b));
        if let Some(n) = (0..a.len().max(b.len())).find(|n| a.get(*n) != b.get(*n)) {
            panic!(
                "{what}: metrics line {} of {} (resumed: {}) differs:\n  {:?}\n  {:?}",
                n + 1,
                a.len(),
                b.len(),
                a.get(n),
                b.get(n)
            );
        }
    }
    let keep = |f: Vec<(String, Vec<u8>)>| {
        f.into_iter()
            .filter(|(name, _)| name != "metrics.jsonl")
            .collect::<Vec<_>>()
    };
    assert_same(&keep(a), &keep(b), &what);
    eprintln!("{what}: {landed} of {kills} kills landed mid-run");
    assert!(landed > 0, "{what}: none of {kills} kills landed mid-run");
}

/// `dir/pretrain.toml`: a small model on `data` for `epochs` epochs of 20 steps, into `out`.
fn pretrain_config(dir: &Path, data: &Path, out: &Path, epochs: u32) -> PathBuf {
    let config = dir.join("pretrain.toml");
    std::fs::write(
        &config,
        format!(
            "dataset = \"{}\"\nout = \"{}\"\n[budget]\nunit_lost = 2.0\n\
             resource_waste = 1.0\ndangerous_area = 10.0\nexposed_low_health = 4.0\n\
             [model]\nd_model = 16\nn_layers = 1\nn_heads = 2\ncontext_len = 3\n\
             max_timestep = 64\n[train]\nepochs = {epochs}\nbatch_size = 32\n\
             max_steps_per_epoch = 20\nlog_every = 5\n[eval]\nepisodes = 0\n",
            data.display(),
            out.display()
        ),
    )
    .unwrap();
    config
}

fn with_resume(mut args: Vec<String>) -> Vec<String> {
    args.push("--resume".into());
    args
}

#[test]
fn killed_runs_resume_to_what_an_uninterrupted_run_writes() {
    let dir = root("all");
    let mut moments = Moments(20_261_222);

    // collect: a killed recording leaves no dataset; the same command again records it whole.
    let data = dir.join("data");
    let collect = strings(&[
        "collect",
        "--env",
        "smac:3m",
        "--policy",
        "heuristic",
        "--quality",
        "mixed",
        "--episodes",
        "1500",
        "--envs",
        "2",
        "--seed",
        "3",
        "--shard-mib",
        "1",
        "--out",
        data.to_str().unwrap(),
    ]);
    stage(&data, &collect, &collect, 3, false, &mut moments);

    // pretrain, checkpointed every epoch.
    let config = pretrain_config(&dir, &data, &dir.join("pre"), 6);
    let pretrain = strings(&["pretrain", "--config", config.to_str().unwrap()]);
    stage(
        &dir.join("pre"),
        &pretrain,
        &with_resume(pretrain.clone()),
        5,
        true,
        &mut moments,
    );

    // finetune from that checkpoint, checkpointed every iteration, with greedy evaluations.
    let config = dir.join("finetune.toml");
    std::fs::write(
        &config,
        format!(
            "checkpoint = \"{}\"\nout = \"{}\"\niterations = 6\nenvs = 2\n\
             episodes_per_env = 2\nhidden = 16\n[ppo]\ncritic_warmup_iterations = 1\n\
             minibatch_size = 16\nactor_lr = 1e-4\n[eval]\nepisodes = 2\n\
             every_iterations = 2\n[lagrangian]\nbound_scale = 0.5\n",
            dir.join("pre/checkpoint").display(),
            dir.join("ft").display()
        ),
    )
    .unwrap();
    let finetune = strings(&["finetune", "--config", config.to_str().unwrap()]);
    stage(
        &dir.join("ft"),
        &finetune,
        &with_resume(finetune.clone()),
        5,
        true,
        &mut moments,
    );

    // train: MAPPO-L (reward scaling, input statistics, an entropy target, a multiplier),
    // HAPPO (an actor and an optimiser per agent, the agents' order drawn from the run's
    // stream) and rMAPPO (recurrent states), checkpointed at every evaluation, with episodes running across checkpoints.
    for (algo, extra) in [
        (
            "mappo-l",
            [
                "ppo.reward_scaling=true",
                "ppo.normalise_observations=true",
                "ppo.entropy_target=0.5",
                "lagrangian.budget={dangerous_area=10.0}",
            ],
        ),
        (
            "happo",
            [
                "ppo.reward_scaling=true",
                "ppo.normalise_observations=true",
                "ppo.entropy_target=0.5",
                "ppo.minibatches=2",
            ],
        ),
        (
            "rmappo",
            [
                "recurrent.chunk_length=5",
                "ppo.entropy_target=0.5",
                "ppo.reward_scaling=false",
                "ppo.normalise_observations=false",
            ],
        ),
    ] {
        let out = dir.join(algo);
        let mut train = strings(&["train", "--algo", algo, "--env", "smac:3m"]);
        for set in [
            format!("out=\"{}\"", out.display()),
            "total_env_steps=16000".into(),
            "envs=2".into(),
            "rollout_steps=50".into(),
            "hidden=16".into(),
            "ppo.epochs=2".into(),
            "eval.every_steps=1000".into(),
            "eval.episodes=2".into(),
        ]
        .into_iter()
        .chain(extra.map(String::from))
        {
            train.extend(["--set".into(), set]);
        }
        stage(
            &out,
            &train,
            &with_resume(train.clone()),
            4,
            true,
            &mut moments,
        );
    }

    // `--resume` on another stage's run says so.
    let resume_in = |mut args: Vec<String>, out: &Path| {
        args.extend([
            "--set".into(),
            format!("out=\"{}\"", out.display()),
            "--resume".into(),
        ]);
        let out = Command::new(env!("CARGO_BIN_EXE_so2-madt"))
            .args(&args)
            .output()
            .unwrap();
        assert!(!out.status.success());
        String::from_utf8(out.stderr).unwrap()
    };
    let err = resume_in(finetune, &dir.join("pre"));
    assert!(err.contains("not a fine-tuning checkpoint"), "{err}");
    let err = resume_in(pretrain, &dir.join("ft"));
    assert!(err.contains("not a pre-training checkpoint"), "{err}");
    let train = strings(&["train", "--algo", "mappo", "--env", "smac:3m"]);
    let err = resume_in(train, &dir.join("ft"));
    assert!(err.contains("not a MAPPO checkpoint"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The effective user, as the owner of a file this process creates.
fn effective_uid(dir: &Path) -> u32 {
    use std::os::unix::fs::MetadataExt;
    let probe = dir.join("uid-probe");
    std::fs::write(&probe, b"").unwrap();
    let uid = std::fs::metadata(&probe).unwrap().uid();
    std::fs::remove_file(&probe).unwrap();
    uid
}

/// Something done to a run directory.
type Change<'a> = &'a dyn Fn(&Path);

/// A `pretrain` run in `out` whose directory `spoil(out)` makes unwritable once the first
/// checkpoint is written: the run must stop with an error that names the path and says
/// `why`, keep its last checkpoint whole (it loads), and after `mend(out)` go on from it to
/// the end with `--resume`. As root (which writes through permissions) the run is made by
/// `nobody`, from a copy of the binary that any user may run, in a directory it owns.
fn spoiled_mid_run(
    name: &str,
    (spoil, mend): (Change<'_>, Change<'_>),
    why: &str,
    prepare: Change<'_>,
) {
    use std::os::unix::fs::PermissionsExt;
    use std::os::unix::process::CommandExt;
    let dir = root(name);
    let mode = |path: &Path, mode: u32| {
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(mode)).unwrap();
    };
    mode(&dir, 0o755);
    let data = dir.join("data");
    run(&strings(&[
        "collect",
        "--env",
        "smac:3m",
        "--policy",
        "heuristic",
        "--quality",
        "mixed",
        "--episodes",
        "200",
        "--seed",
        "4",
        "--out",
        data.to_str().unwrap(),
    ]));
    let nobody = (effective_uid(&dir) == 0).then_some(65_534);
    let bin = dir.join("so2-madt");
    std::fs::copy(env!("CARGO_BIN_EXE_so2-madt"), &bin).unwrap();
    mode(&bin, 0o755);
    let out = dir.join("pre");
    std::fs::create_dir(&out).unwrap();
    prepare(&out);
    if let Some(id) = nobody {
        std::os::unix::fs::chown(&out, Some(id), Some(id)).unwrap();
    }
    let config = pretrain_config(&dir, &data, &out, 40);
    let pretrain = |resume: bool| {
        let mut cmd = Command::new(&bin);
        cmd.args(["pretrain", "--config", config.to_str().unwrap()])
            .args(resume.then_some("--resume"))
            .stdout(Stdio::null())
            .stderr(Stdio::piped());
        if let Some(id) = nobody {
            cmd.uid(id).gid(id);
        }
        cmd.spawn().expect("the binary starts")
    };

    let mut child = pretrain(false);
    while checkpointed(&out).is_none() {
        assert!(
            child.try_wait().unwrap().is_none(),
            "{name}: the run ended before its first checkpoint"
        );
        std::thread::sleep(Duration::from_millis(1));
    }
    spoil(&out);
    let failed = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&failed.stderr);
    assert!(!failed.status.success(), "{name}: the run went on: {err}");
    assert!(
        err.starts_with("error:")
            && !err.contains("panicked")
            && err.contains(&out.display().to_string())
            && err.contains(why),
        "{name}: not a clear error: {err}"
    );
    eprintln!("{name}: {}", err.trim());
    // The last checkpoint written is whole and loads.
    let ckpt = out.join("checkpoint");
    run(&strings(&[
        "evaluate",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--episodes",
        "1",
        "--envs",
        "1",
    ]));
    let epochs_done = || -> serde_json::Value {
        let state: serde_json::Value =
            serde_json::from_slice(&std::fs::read(ckpt.join("trainer.json")).unwrap()).unwrap();
        state["epochs_done"].clone()
    };
    let stopped = epochs_done().as_u64().unwrap();
    assert!(
        (1..40).contains(&stopped),
        "{name}: stopped after {stopped}"
    );
    mend(&out);
    let resumed = pretrain(true).wait_with_output().unwrap();
    assert!(
        resumed.status.success(),
        "{name}: {}",
        String::from_utf8_lossy(&resumed.stderr)
    );
    assert_eq!(epochs_done(), 40, "{name}");
    drop(std::fs::remove_dir_all(&dir));
}

#[test]
fn an_unwritable_run_directory_is_a_clear_error_that_keeps_the_last_checkpoint() {
    use std::os::unix::fs::PermissionsExt;
    let mode = |mode: u32| {
        move |out: &Path| {
            std::fs::set_permissions(out, std::fs::Permissions::from_mode(mode)).unwrap();
        }
    };
    spoiled_mid_run(
        "read-only",
        (&mode(0o555), &mode(0o755)),
        "ermission denied",
        &|_| {},
    );
}

/// A tmpfs mounted for a test, unmounted however the test ends.
struct Mounted(PathBuf);

impl Drop for Mounted {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).status();
    }
}

#[test]
fn a_full_disk_is_a_clear_error_that_keeps_the_last_checkpoint() {
    // The run directory is a small tmpfs that the test fills once the first checkpoint is
    // written. Mounting needs root (as in CI); elsewhere there is no disk to fill.
    let probe = root("mount-probe");
    if effective_uid(&probe) != 0 {
        eprintln!("skipped: mounting a tmpfs to fill needs root");
        return;
    }
    drop(std::fs::remove_dir_all(&probe));
    let mounted = std::cell::RefCell::new(None);
    let filler = |out: &Path| out.join("filler");
    let fill = |out: &Path| {
        use std::io::Write;
        let mut f = std::fs::File::create(filler(out)).unwrap();
        let block = vec![0u8; 1 << 16];
        while f.write_all(&block).and_then(|()| f.sync_data()).is_ok() {}
    };
    let free = |out: &Path| std::fs::remove_file(filler(out)).unwrap();
    spoiled_mid_run(
        "disk-full",
        (&fill, &free),
        "No space left on device",
        &|out| {
            let status = Command::new("mount")
                .args(["-t", "tmpfs", "-o", "size=16m", "tmpfs"])
                .arg(out)
                .status()
                .expect("mount runs");
            assert!(status.success(), "mounting a tmpfs on {}", out.display());
            *mounted.borrow_mut() = Some(Mounted(out.to_path_buf()));
        },
    );
    drop(mounted);
    // What the mount point kept from being removed.
    drop(std::fs::remove_dir_all(root("disk-full")));
}
