//! Data-parallel training across processes, on MPI (the `mpi` feature, over the system's
//! OpenMPI or MPICH): `mpirun -np N so2-madt train ...`.
//!
//! A run split across `N` processes is the run of one process, cut up: the config describes
//! the whole batch (`envs` environments), each process steps its consecutive share of them
//! ([`share_of`](madt_ppo::share_of)), and every batch-wide quantity is computed over all of
//! them through [`Collective`]: the rollout's action draws (every process advances one
//! shared stream and draws its own rows' part of it), the minibatches (the same split of
//! the whole batch, each process keeping its samples), the advantages' and the value
//! targets' moments, the observation and reward statistics, the KL that stops the epochs,
//! and the gradients (each share's mean gradient weighted by its share of the minibatch,
//! summed). Up to the order of floating-point sums, `N` processes give the weights one
//! process gives; `tests/distributed.rs` checks it to 1e-5.
//!
//! Rank 0 alone writes the run directory (metrics, checkpoints, evaluations); the other
//! ranks read a checkpoint to resume. A checkpoint holds the whole batch's state, so a run
//! resumes at any `N` that divides `envs`. The parameters start as rank 0's (broadcast) and
//! every [`CHECK_EVERY`] updates all ranks compare a checksum of them, stopping the run
//! with an error that names the first update they differ at.
//!
//! The process group is the process's: [`init`] (the binary calls it first) joins the MPI
//! job the process was started in, and [`world`] gives it to the trainers; a process that
//! did not call it, or was not started by `mpirun`, is a group of one.
//!
//! ```
//! use so2_madt::distributed;
//! use so2_madt::ppo::Collective;
//!
//! let group = distributed::world();
//! assert_eq!((group.rank(), group.size()), (0, 1));
//! let mut sums = [1.0, 2.0];
//! group.sum(&mut sums);
//! assert_eq!(sums, [1.0, 2.0]);
//! ```

use std::sync::OnceLock;

use madt_ppo::Collective;

/// Updates between two checksums of the parameters across the ranks.
pub const CHECK_EVERY: u64 = 10;

/// The environment variables an MPI launcher sets in the processes it starts (OpenMPI's,
/// then MPICH's and Intel MPI's Hydra, then PMIx's), with the job's size.
const LAUNCHER_SIZE: [&str; 3] = ["OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "PMIX_SIZE"];

/// The processes of one run (MPI's world communicator), or this process alone.
pub struct Group {
    #[cfg(feature = "mpi")]
    mpi: Option<mpi_group::MpiGroup>,
}

impl std::fmt::Debug for Group {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Group")
            .field("rank", &self.rank())
            .field("size", &self.size())
            .finish()
    }
}

static WORLD: OnceLock<Group> = OnceLock::new();

/// The process's group: the MPI job [`init`] joined, else this process alone.
pub fn world() -> &'static Group {
    WORLD.get_or_init(Group::alone)
}

/// Keeps MPI running; dropping it ends MPI in this process (`MPI_Finalize`), after which no
/// collective may be called.
pub struct World {
    #[cfg(feature = "mpi")]
    _universe: Option<mpi::environment::Universe>,
}

/// The size of the MPI job this process was started in by a launcher (`mpirun`, `srun`
/// with PMI), if it was.
pub fn launched_size() -> Option<usize> {
    LAUNCHER_SIZE
        .iter()
        .find_map(|v| std::env::var(v).ok())
        .and_then(|s| s.trim().parse().ok())
}

/// Joins the MPI job this process was started in (once, before any trainer runs): with the
/// `mpi` feature and a launcher's environment, MPI is initialised and [`world`] becomes the
/// job's group; otherwise the process stays alone.
///
/// # Errors
/// Started by a launcher into a job of more than one process without the `mpi` feature
/// (each would run the whole command alone, over the same files), or when MPI cannot give
/// the thread support the trainers need (calls from one thread at a time, not only the
/// main one), or when called twice.
pub fn init() -> anyhow::Result<World> {
    #[cfg(feature = "mpi")]
    {
        if launched_size().is_some() {
            let (universe, group) = mpi_group::MpiGroup::init()?;
            WORLD
                .set(Group { mpi: Some(group) })
                .map_err(|_| anyhow::anyhow!("distributed::init was called twice"))?;
            return Ok(World {
                _universe: Some(universe),
            });
        }
        Ok(World { _universe: None })
    }
    #[cfg(not(feature = "mpi"))]
    {
        refuse_without_mpi(launched_size().unwrap_or(1))?;
        Ok(World {})
    }
}

/// A build without the `mpi` feature started as one of `size` processes: refused unless
/// alone.
#[cfg_attr(feature = "mpi", allow(dead_code))]
fn refuse_without_mpi(size: usize) -> anyhow::Result<()> {
    anyhow::ensure!(
        size <= 1,
        "started by an MPI launcher as one of {size} processes, but this so2-madt was built \
         without the `mpi` feature: each process would run the whole command alone over the \
         same files. Build with `--features mpi` (scripts/setup-mpi.sh installs OpenMPI), or \
         run one process"
    );
    Ok(())
}

impl Group {
    /// This process alone.
    pub fn alone() -> Self {
        Self {
            #[cfg(feature = "mpi")]
            mpi: None,
        }
    }

    /// This process's rank.
    pub fn rank(&self) -> usize {
        #[cfg(feature = "mpi")]
        if let Some(m) = &self.mpi {
            return m.rank;
        }
        0
    }

    /// The number of processes.
    pub fn size(&self) -> usize {
        #[cfg(feature = "mpi")]
        if let Some(m) = &self.mpi {
            return m.size;
        }
        1
    }

    /// Whether this is rank 0, the one that writes.
    pub fn is_root(&self) -> bool {
        self.rank() == 0
    }

    /// `values` set to rank 0's on every rank.
    pub fn broadcast(&self, values: &mut [f32]) {
        #[cfg(feature = "mpi")]
        if let Some(m) = &self.mpi {
            m.broadcast(values);
        }
        let _ = values;
    }

    /// Every rank's `local` bytes, in rank order, on every rank.
    pub fn gather_bytes(&self, local: &[u8]) -> Vec<Vec<u8>> {
        #[cfg(feature = "mpi")]
        if let Some(m) = &self.mpi {
            return m.gather_bytes(local);
        }
        vec![local.to_vec()]
    }

    /// Checks that every rank holds the same `value` (a checksum of what should be
    /// identical), failing on every rank if not.
    ///
    /// # Errors
    /// When two ranks differ: the message names `what` and each rank's value.
    pub fn agree(&self, what: &str, value: u64) -> anyhow::Result<()> {
        if self.size() == 1 {
            return Ok(());
        }
        let all = self.gather_bytes(&value.to_le_bytes());
        let values: Vec<u64> = all
            .iter()
            .map(|b| u64::from_le_bytes(b.as_slice().try_into().unwrap_or([0; 8])))
            .collect();
        anyhow::ensure!(
            values.iter().all(|v| *v == values[0]),
            "the ranks no longer agree on {what}: checksums {values:x?} (rank order); the run \
             stops rather than train diverged copies. The last checkpoint is intact"
        );
        Ok(())
    }

    /// Ends every process of the job with `code` (`MPI_Abort`): what a rank that failed
    /// does, so that the others do not wait for it in their next collective forever.
    pub fn abort(&self, code: i32) -> ! {
        #[cfg(feature = "mpi")]
        if let Some(m) = &self.mpi {
            m.abort(code);
        }
        std::process::exit(code)
    }
}

/// What this process's collectives have cost so far: calls, bytes it sent, and seconds in
/// them (waiting for the other ranks included).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CollectiveCost {
    /// Collectives called.
    pub calls: u64,
    /// Bytes this process contributed.
    pub bytes: u64,
    /// Wall time in them.
    pub seconds: f64,
}

impl Group {
    /// The cost of this process's collectives since it started (zero alone).
    pub fn cost(&self) -> CollectiveCost {
        #[cfg(feature = "mpi")]
        if let Some(m) = &self.mpi {
            return m.cost();
        }
        CollectiveCost::default()
    }
}

/// FNV-1a over the bits of every value of `parts`: the parameters' checksum the ranks compare.
pub fn checksum<'a>(parts: impl IntoIterator<Item = &'a [f32]>) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for part in parts {
        for v in part {
            h = (h ^ u64::from(v.to_bits())).wrapping_mul(0x0100_0000_01b3);
        }
    }
    h
}

impl Collective for Group {
    fn rank(&self) -> usize {
        Group::rank(self)
    }

    fn size(&self) -> usize {
        Group::size(self)
    }

    fn sum(&self, values: &mut [f64]) {
        #[cfg(feature = "mpi")]
        if let Some(m) = &self.mpi {
            m.reduce(values, mpi_group::Op::Sum);
        }
        let _ = values;
    }

    fn sum_f32(&self, values: &mut [f32]) {
        #[cfg(feature = "mpi")]
        if let Some(m) = &self.mpi {
            m.reduce(values, mpi_group::Op::Sum);
        }
        let _ = values;
    }

    fn max(&self, values: &mut [f64]) {
        #[cfg(feature = "mpi")]
        if let Some(m) = &self.mpi {
            m.reduce(values, mpi_group::Op::Max);
        }
        let _ = values;
    }
}

#[cfg(feature = "mpi")]
mod mpi_group {
    use std::sync::Mutex;
    use std::sync::atomic::{AtomicU64, Ordering};
    use std::time::Instant;

    use mpi::Threading;
    use mpi::collective::SystemOperation;
    use mpi::datatype::PartitionMut;
    use mpi::traits::*;

    /// MPI's world communicator, its calls serialised by a lock (the trainers call from a
    /// pool worker, not the thread that initialised MPI: `MPI_THREAD_SERIALIZED`).
    pub(super) struct MpiGroup {
        world: Mutex<mpi::topology::SimpleCommunicator>,
        pub(super) rank: usize,
        pub(super) size: usize,
        calls: AtomicU64,
        bytes: AtomicU64,
        nanos: AtomicU64,
    }

    // SAFETY: the communicator is a handle MPI lets any thread use when the library runs
    // at MPI_THREAD_SERIALIZED or above (checked in `init`) and calls do not overlap, which
    // the lock around every call ensures.
    unsafe impl Send for MpiGroup {}
    unsafe impl Sync for MpiGroup {}

    pub(super) enum Op {
        Sum,
        Max,
    }

    impl MpiGroup {
        pub(super) fn init() -> anyhow::Result<(mpi::environment::Universe, Self)> {
            let (universe, threading) = mpi::initialize_with_threading(Threading::Serialized)
                .ok_or_else(|| anyhow::anyhow!("MPI was initialised already"))?;
            anyhow::ensure!(
                threading >= Threading::Serialized,
                "this MPI library gives thread support {threading:?}; the trainers need \
                 Serialized (calls from any one thread at a time)"
            );
            let world = universe.world();
            let (rank, size) = (world.rank() as usize, world.size() as usize);
            Ok((
                universe,
                Self {
                    world: Mutex::new(world),
                    rank,
                    size,
                    calls: AtomicU64::new(0),
                    bytes: AtomicU64::new(0),
                    nanos: AtomicU64::new(0),
                },
            ))
        }

        pub(super) fn cost(&self) -> super::CollectiveCost {
            super::CollectiveCost {
                calls: self.calls.load(Ordering::Relaxed),
                bytes: self.bytes.load(Ordering::Relaxed),
                seconds: self.nanos.load(Ordering::Relaxed) as f64 * 1e-9,
            }
        }

        /// `call` on the communicator, counted as one collective of `bytes`.
        fn timed<R>(
            &self,
            bytes: usize,
            call: impl FnOnce(&mpi::topology::SimpleCommunicator) -> R,
        ) -> R {
            let world = self.world();
            let start = Instant::now();
            let r = call(&world);
            let nanos = start.elapsed().as_nanos() as u64;
            self.calls.fetch_add(1, Ordering::Relaxed);
            self.bytes.fetch_add(bytes as u64, Ordering::Relaxed);
            self.nanos.fetch_add(nanos, Ordering::Relaxed);
            r
        }

        fn world(&self) -> std::sync::MutexGuard<'_, mpi::topology::SimpleCommunicator> {
            // A panic while holding the lock happened outside MPI's calls (there are none
            // that unwind): the communicator itself is as it was.
            self.world
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner)
        }

        pub(super) fn reduce<T: Equivalence + Copy>(&self, values: &mut [T], op: Op) {
            let send = values.to_vec();
            let op = match op {
                Op::Sum => SystemOperation::sum(),
                Op::Max => SystemOperation::max(),
            };
            let bytes = std::mem::size_of_val(values);
            self.timed(bytes, |w| w.all_reduce_into(&send[..], values, op));
        }

        pub(super) fn broadcast(&self, values: &mut [f32]) {
            let bytes = std::mem::size_of_val(values);
            self.timed(bytes, |w| w.process_at_rank(0).broadcast_into(values));
        }

        fn counts_of(&self, len: usize) -> Vec<i32> {
            let mut counts = vec![0i32; self.size];
            let len = i32::try_from(len).expect("a message under 2^31 values");
            self.timed(4, |w| w.all_gather_into(&len, &mut counts[..]));
            counts
        }

        /// Every rank's `local` into `out`, in rank order; returns each rank's count.
        fn gather_into<T: Equivalence + Copy + Default>(
            &self,
            local: &[T],
            out: &mut Vec<T>,
        ) -> Vec<i32> {
            let counts = self.counts_of(local.len());
            let displs: Vec<i32> = counts
                .iter()
                .scan(0, |at, c| {
                    let d = *at;
                    *at += c;
                    Some(d)
                })
                .collect();
            out.clear();
            out.resize(counts.iter().map(|c| *c as usize).sum(), T::default());
            let mut part = PartitionMut::new(&mut out[..], &counts[..], &displs[..]);
            let bytes = std::mem::size_of_val(local);
            self.timed(bytes, |w| w.all_gather_varcount_into(local, &mut part));
            counts
        }

        pub(super) fn gather_bytes(&self, local: &[u8]) -> Vec<Vec<u8>> {
            let mut all = Vec::new();
            let counts = self.gather_into(local, &mut all);
            let mut at = 0;
            counts
                .iter()
                .map(|c| {
                    let part = all[at..at + *c as usize].to_vec();
                    at += *c as usize;
                    part
                })
                .collect()
        }

        pub(super) fn abort(&self, code: i32) -> ! {
            self.world().abort(code)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_job_of_several_processes_is_refused_without_the_feature() {
        assert!(refuse_without_mpi(1).is_ok());
        let e = refuse_without_mpi(4).unwrap_err().to_string();
        assert!(
            e.contains("one of 4 processes") && e.contains("--features mpi"),
            "{e}"
        );
    }

    /// A process alone: every collective leaves its values, the checks pass.
    #[test]
    fn alone_every_collective_is_the_identity() {
        let g = Group::alone();
        assert_eq!((g.rank(), g.size(), g.is_root()), (0, 1, true));
        let (mut a, mut b, mut c) = ([1.5f64, -2.0], [3.0f32], [0.25f32, 4.0]);
        Collective::sum(&g, &mut a);
        Collective::max(&g, &mut a);
        Collective::sum_f32(&g, &mut b);
        g.broadcast(&mut c);
        assert_eq!((a, b, c), ([1.5, -2.0], [3.0], [0.25, 4.0]));
        assert_eq!(g.gather_bytes(b"abc"), vec![b"abc".to_vec()]);
        assert!(g.agree("anything", 7).is_ok());
        assert_eq!(g.cost(), CollectiveCost::default());
    }

    /// The parameters' checksum sees every bit and the order of the values.
    #[test]
    fn the_checksum_sees_every_bit_and_the_order() {
        let base = checksum([&[1.0f32, 2.0][..], &[3.0][..]]);
        assert_eq!(base, checksum([&[1.0f32, 2.0][..], &[3.0][..]]));
        let next = f32::from_bits(2.0f32.to_bits() + 1);
        for other in [
            checksum([&[1.0f32, next][..], &[3.0][..]]),
            checksum([&[2.0f32, 1.0][..], &[3.0][..]]),
            checksum([&[1.0f32, 2.0, 3.0][..], &[-0.0][..]]),
        ] {
            assert_ne!(base, other);
        }
    }
}
