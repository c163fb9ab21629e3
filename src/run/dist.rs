//! Data-parallel training across processes: what the training loop needs from the ranks it
//! trains with, and the bucketed gradient reduction that overlaps communication with backward.
//!
//! The loop knows only a [`Comm`]: its rank, how many there are, "sum these values", "gather
//! these", "am I rank 0". [`Local`] is the single process (every operation the identity);
//! with the `mpi` cargo feature, [`init`] starts an MPI communicator when the program runs
//! under `mpirun`.
//!
//! Rules of a data-parallel run:
//! - every rank computes the same shuffle from the seed; each global batch of `m` samples is
//!   split into contiguous shards, rank `r` taking positions `⌊r·m/R⌋ .. ⌊(r+1)·m/R⌋` (sizes
//!   differ by at most one; a final batch smaller than the rank count is dropped);
//! - rank `r` scales its loss by `s_r = n_r·R/m`, the gradients are summed over ranks and
//!   divided by `R`, which is the gradient of the mean loss over the global batch, so every
//!   rank takes the same Adam step;
//! - `GradSync` sends gradients in buckets as soon as backward has finished them (through the
//!   ready hook of [`Gradients`]), while backward goes on.

use super::error::{Result, RunError};
use crate::params::{Gradients, ParamId, ParamStore};
use crate::tensor::Tensor;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::Receiver;
use std::sync::{Arc, Mutex};
use std::time::Instant;

/// The processes of a data-parallel run, as the training loop sees them. Collective calls must
/// be made by every rank in the same order. A failed collective ends every rank (it does not
/// return an error).
pub trait Comm: Send + Sync {
    fn rank(&self) -> usize;
    fn size(&self) -> usize;
    fn is_root(&self) -> bool {
        self.rank() == 0
    }
    /// Elementwise sum over ranks, in place.
    fn all_reduce_f64(&self, buf: &mut [f64]);
    /// Starts an elementwise sum over ranks; [`Pending::wait`] gives it.
    fn start_all_reduce_f32(&self, buf: Vec<f32>) -> Pending;
    /// Every rank's `local` (lengths may differ), in rank order.
    fn all_gather_f32(&self, local: &[f32]) -> Vec<Vec<f32>>;
    fn all_gather_u64(&self, v: u64) -> Vec<u64>;
    /// Rank 0's `buf` on every rank.
    fn broadcast_f32(&self, buf: &mut [f32]);
    fn barrier(&self);
    /// Seconds spent so far blocked on communication.
    fn wait_seconds(&self) -> f64;
    /// Ends every rank with exit code `code` (after a fatal error on this one).
    fn abort(&self, code: i32) -> !;
    /// Shuts communication down cleanly (every rank, at the end of the run).
    fn close(&self);
}

/// A reduction in flight.
pub struct Pending {
    inner: PendingInner,
}

enum PendingInner {
    Done(Vec<f32>),
    Waiting(Receiver<Vec<f32>>, Arc<AtomicU64>),
}

impl Pending {
    pub fn done(v: Vec<f32>) -> Pending {
        Pending {
            inner: PendingInner::Done(v),
        }
    }
    /// A result that arrives on `rx`; time blocked in [`Pending::wait`] is added (in ns) to
    /// `waited`.
    pub fn waiting(rx: Receiver<Vec<f32>>, waited: Arc<AtomicU64>) -> Pending {
        Pending {
            inner: PendingInner::Waiting(rx, waited),
        }
    }
    pub fn wait(self) -> Vec<f32> {
        match self.inner {
            PendingInner::Done(v) => v,
            PendingInner::Waiting(rx, waited) => {
                let t = Instant::now();
                let v = rx
                    .recv()
                    .expect("dist: the communication thread ended during a reduction");
                waited.fetch_add(t.elapsed().as_nanos() as u64, Ordering::Relaxed);
                v
            }
        }
    }
}

/// One process: rank 0 of 1; every collective is the identity.
#[derive(Debug, Default, Clone, Copy)]
pub struct Local;

impl Comm for Local {
    fn rank(&self) -> usize {
        0
    }
    fn size(&self) -> usize {
        1
    }
    fn all_reduce_f64(&self, _: &mut [f64]) {}
    fn start_all_reduce_f32(&self, buf: Vec<f32>) -> Pending {
        Pending::done(buf)
    }
    fn all_gather_f32(&self, local: &[f32]) -> Vec<Vec<f32>> {
        vec![local.to_vec()]
    }
    fn all_gather_u64(&self, v: u64) -> Vec<u64> {
        vec![v]
    }
    fn broadcast_f32(&self, _: &mut [f32]) {}
    fn barrier(&self) {}
    fn wait_seconds(&self) -> f64 {
        0.0
    }
    fn abort(&self, code: i32) -> ! {
        std::process::exit(code)
    }
    fn close(&self) {}
}

/// The loader shards batches; the trainer shards the test split the same way.
pub use crate::data::shard_range;

/// Whether this process was started by an MPI launcher as one of several ranks.
pub(crate) fn launched_with_ranks() -> Option<usize> {
    [
        "OMPI_COMM_WORLD_SIZE",
        "PMI_SIZE",
        "PMIX_SIZE",
        "MPI_LOCALNRANKS",
    ]
    .iter()
    .find_map(|k| std::env::var(k).ok()?.parse::<usize>().ok())
    .filter(|&n| n > 1)
}

/// The communicator for this process: MPI's world when launched by `mpirun` with several
/// ranks (and built with the `mpi` feature), else [`Local`]. A collective that does not
/// complete within `timeout_s` seconds ends every rank with an error naming the rank that
/// gave up.
pub fn init(timeout_s: f64) -> Result<Arc<dyn Comm>> {
    match launched_with_ranks() {
        None => Ok(Arc::new(Local)),
        Some(n) => start_mpi(n, timeout_s),
    }
}

#[cfg(feature = "mpi")]
fn start_mpi(_n: usize, timeout_s: f64) -> Result<Arc<dyn Comm>> {
    Ok(Arc::new(mpi_comm::MpiComm::start(timeout_s)?))
}

#[cfg(not(feature = "mpi"))]
fn start_mpi(n: usize, _: f64) -> Result<Arc<dyn Comm>> {
    Err(RunError::NoMpi(n))
}

/// A cheap hash of a model's tensors (values and buffers) and of extra vectors (loss
/// parameters), bit-exact: equal hashes on every rank mean identical weights.
pub(crate) fn weights_hash(params: &ParamStore, extra: &[&[f32]]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut mix = |v: &[f32]| {
        for x in v {
            h = (h ^ x.to_bits() as u64).wrapping_mul(0x0000_0100_0000_01b3);
        }
        h = h.rotate_left(17) ^ v.len() as u64;
    };
    for (_, p) in params.iter() {
        mix(p.value.data());
    }
    for e in extra {
        mix(e);
    }
    h
}

/// Stops the run with an error naming the ranks whose weights differ from rank 0's.
pub(crate) fn check_same_weights(comm: &dyn Comm, hash: u64, when: &str) -> Result<()> {
    let all = comm.all_gather_u64(hash);
    let bad: Vec<String> = all
        .iter()
        .enumerate()
        .filter(|(_, &h)| h != all[0])
        .map(|(r, h)| format!("rank {r} ({h:016x})"))
        .collect();
    if !bad.is_empty() {
        return Err(RunError::RanksDiverged {
            when: when.to_string(),
            ranks: bad.join(", "),
            root: all[0],
        });
    }
    Ok(())
}

/// Gradient buckets being filled and in flight during one backward.
struct Buckets {
    comm: Arc<dyn Comm>,
    cap: usize,
    cur: Vec<f32>,
    cur_ids: Vec<ParamId>,
    /// Per parameter: already in a bucket (or not trainable).
    sent: Vec<bool>,
    flight: Vec<(Vec<ParamId>, Pending)>,
}

impl Buckets {
    fn add(&mut self, id: ParamId, g: &Tensor) {
        if std::mem::replace(&mut self.sent[id.0], true) {
            return;
        }
        self.cur.extend_from_slice(g.data());
        self.cur_ids.push(id);
        if self.cur.len() >= self.cap {
            self.flush();
        }
    }
    fn flush(&mut self) {
        if self.cur_ids.is_empty() {
            return;
        }
        let buf = std::mem::take(&mut self.cur);
        let p = self.comm.start_all_reduce_f32(buf);
        self.flight.push((std::mem::take(&mut self.cur_ids), p));
    }
}

/// Averages gradients over ranks, in buckets of about `bucket_bytes` sent while backward is
/// still running. Bucket contents follow the order in which backward finishes the gradients,
/// which is the same on every rank.
pub(crate) struct GradSync {
    comm: Arc<dyn Comm>,
    cap: usize,
    /// Contributions per parameter in one backward, learnt from the first step (which reduces
    /// everything after its backward); from then on the ready hook sends each gradient once
    /// its last contribution is in.
    expected: Option<Vec<u32>>,
    state: Arc<Mutex<Option<Buckets>>>,
}

impl GradSync {
    /// PyTorch DDP's default bucket size.
    pub const DEFAULT_BUCKET_BYTES: usize = 25 << 20;

    pub fn new(comm: Arc<dyn Comm>, bucket_bytes: usize) -> GradSync {
        GradSync {
            comm,
            cap: (bucket_bytes / 4).max(1),
            expected: None,
            state: Arc::new(Mutex::new(None)),
        }
    }

    /// The gradient accumulator for one backward: on several ranks, with the hook that puts
    /// each finished gradient into a bucket.
    pub fn gradients(&mut self, params: &ParamStore) -> Gradients {
        let n = params.len();
        if self.comm.size() == 1 {
            return Gradients::new(n);
        }
        *self.state.lock().expect("dist: bucket lock") = Some(Buckets {
            comm: Arc::clone(&self.comm),
            cap: self.cap,
            cur: Vec::new(),
            cur_ids: Vec::new(),
            sent: params.iter().map(|(_, p)| !p.trainable).collect(),
            flight: Vec::new(),
        });
        match &self.expected {
            Some(e) => {
                let state = Arc::clone(&self.state);
                Gradients::new(n).on_ready(
                    e.clone(),
                    Box::new(move |id, g| {
                        if let Some(b) = state.lock().expect("dist: bucket lock").as_mut() {
                            b.add(id, g);
                        }
                    }),
                )
            }
            None => Gradients::new(n),
        }
    }

    /// After backward: sends what the hook has not sent yet, waits for every bucket and
    /// replaces each trainable parameter's gradient by its mean over ranks.
    pub fn finish(&mut self, grads: &mut Gradients, params: &ParamStore) -> Result<()> {
        let size = self.comm.size();
        if size == 1 {
            return Ok(());
        }
        if self.expected.is_none() {
            self.expected = Some(grads.contributions().to_vec());
        }
        let mut b = self
            .state
            .lock()
            .expect("dist: bucket lock")
            .take()
            .expect("GradSync::finish without GradSync::gradients");
        for (id, p) in params.iter() {
            if !b.sent[id.0] {
                match grads.get(id) {
                    Some(g) => b.add(id, g),
                    None => return Err(RunError::NoGradient(p.name.clone())),
                }
            }
        }
        b.flush();
        let inv = 1.0 / size as f32;
        for (ids, pending) in b.flight.drain(..) {
            let v = pending.wait();
            let mut off = 0;
            for id in ids {
                let g = grads.get_mut(id).expect("a sent gradient exists");
                let len = g.len();
                for (d, &s) in g.data_mut().iter_mut().zip(&v[off..off + len]) {
                    *d = s * inv;
                }
                off += len;
            }
            debug_assert_eq!(off, v.len());
        }
        Ok(())
    }
}

#[cfg(feature = "mpi")]
mod mpi_comm {
    //! MPI through one communication thread: it initialises MPI, makes every MPI call
    //! (`MPI_THREAD_FUNNELED` would do; MULTIPLE is asked for so that `abort` may come from any
    //! thread), and serves the training thread's requests in order. Each collective is
    //! non-blocking, polled with a short back-off (so a waiting rank leaves the cores to the
    //! compute threads), and bounded by a timeout after which every rank is aborted.

    use super::{Comm, Pending};
    use crate::run::error::{Result, RunError};
    use mpi::collective::{CommunicatorCollectives, Root, SystemOperation};
    use mpi::datatype::{Equivalence, PartitionMut};
    use mpi::environment::Universe;
    use mpi::request::{LocalScope, Request, Scope};
    use mpi::topology::{Communicator, SimpleCommunicator};
    use mpi::Threading;
    use std::sync::atomic::{AtomicU64, Ordering};
    use std::sync::mpsc::{channel, sync_channel, Receiver, Sender, SyncSender};
    use std::sync::{Arc, Mutex};
    use std::thread::JoinHandle;
    use std::time::{Duration, Instant};

    enum Job {
        ReduceF32(Vec<f32>, SyncSender<Vec<f32>>),
        ReduceF64(Vec<f64>, SyncSender<Vec<f64>>),
        GatherF32(Vec<f32>, SyncSender<Vec<Vec<f32>>>),
        GatherU64(u64, SyncSender<Vec<u64>>),
        BroadcastF32(Vec<f32>, SyncSender<Vec<f32>>),
        Barrier(SyncSender<()>),
        Stop,
    }

    pub struct MpiComm {
        rank: usize,
        size: usize,
        tx: Mutex<Sender<Job>>,
        waited: Arc<AtomicU64>,
        thread: Mutex<Option<JoinHandle<()>>>,
    }

    fn abort_world(code: i32) -> ! {
        // SAFETY: MPI is initialised (the communication thread did it before any rank number
        // was handed out) and MPI_Abort takes no Rust-side state.
        unsafe {
            mpi::ffi::MPI_Abort(mpi::ffi::RSMPI_COMM_WORLD, code);
        }
        std::process::exit(code)
    }

    impl MpiComm {
        pub fn start(timeout_s: f64) -> Result<MpiComm> {
            let (tx, rx) = channel::<Job>();
            let (itx, irx) = channel::<Result<(usize, usize), String>>();
            let timeout = Duration::from_secs_f64(timeout_s.max(1.0));
            let thread = std::thread::Builder::new()
                .name("lieposenet-mpi".into())
                .spawn(move || serve(rx, itx, timeout))
                .map_err(|e| RunError::Mpi(format!("cannot start the MPI thread: {e}")))?;
            let (rank, size) = irx
                .recv()
                .map_err(|_| RunError::Mpi("the MPI thread ended during MPI_Init".into()))?
                .map_err(RunError::Mpi)?;
            // A panic anywhere on this rank ends every rank instead of leaving them waiting.
            let default = std::panic::take_hook();
            std::panic::set_hook(Box::new(move |info| {
                default(info);
                // Straight to the process's stderr: under the test harness `eprintln!` and the
                // default hook write into a capture buffer that MPI_Abort would discard.
                use std::io::Write;
                let _ = writeln!(
                    std::io::stderr().lock(),
                    "error: rank {rank} of {size} panicked: {info}; aborting every rank"
                );
                abort_world(101);
            }));
            Ok(MpiComm {
                rank,
                size,
                tx: Mutex::new(tx),
                waited: Arc::new(AtomicU64::new(0)),
                thread: Mutex::new(Some(thread)),
            })
        }

        fn send(&self, job: Job) {
            self.tx
                .lock()
                .expect("dist: sender lock")
                .send(job)
                .expect("dist: the MPI thread has ended");
        }

        /// Sends a job and blocks on its answer, counting the time as waiting.
        fn call<T>(&self, make: impl FnOnce(SyncSender<T>) -> Job) -> T {
            let t = Instant::now();
            let (rtx, rrx) = sync_channel(1);
            self.send(make(rtx));
            let v = rrx.recv().expect("dist: the MPI thread has ended");
            self.waited
                .fetch_add(t.elapsed().as_nanos() as u64, Ordering::Relaxed);
            v
        }
    }

    impl Comm for MpiComm {
        fn rank(&self) -> usize {
            self.rank
        }
        fn size(&self) -> usize {
            self.size
        }
        fn all_reduce_f64(&self, buf: &mut [f64]) {
            let v = self.call(|r| Job::ReduceF64(buf.to_vec(), r));
            buf.copy_from_slice(&v);
        }
        fn start_all_reduce_f32(&self, buf: Vec<f32>) -> Pending {
            let (rtx, rrx) = sync_channel(1);
            self.send(Job::ReduceF32(buf, rtx));
            Pending::waiting(rrx, Arc::clone(&self.waited))
        }
        fn all_gather_f32(&self, local: &[f32]) -> Vec<Vec<f32>> {
            self.call(|r| Job::GatherF32(local.to_vec(), r))
        }
        fn all_gather_u64(&self, v: u64) -> Vec<u64> {
            self.call(|r| Job::GatherU64(v, r))
        }
        fn broadcast_f32(&self, buf: &mut [f32]) {
            let v = self.call(|r| Job::BroadcastF32(buf.to_vec(), r));
            buf.copy_from_slice(&v);
        }
        fn barrier(&self) {
            self.call(Job::Barrier)
        }
        fn wait_seconds(&self) -> f64 {
            self.waited.load(Ordering::Relaxed) as f64 * 1e-9
        }
        fn abort(&self, code: i32) -> ! {
            abort_world(code)
        }
        fn close(&self) {
            if let Some(t) = self.thread.lock().expect("dist: thread lock").take() {
                self.send(Job::Stop);
                let _ = t.join();
            }
        }
    }

    /// Polls `req` until it completes; past `timeout`, reports which collective this rank
    /// gave up on and aborts every rank.
    fn complete<'a, D: ?Sized, S: Scope<'a>>(
        mut req: Request<'a, D, S>,
        ctx: &Ctx,
        what: &str,
        len: usize,
    ) {
        let t0 = Instant::now();
        let mut polls = 0u32;
        loop {
            match req.test() {
                Ok(_) => return,
                Err(r) => req = r,
            }
            polls += 1;
            if polls < 64 {
                std::hint::spin_loop();
            } else if polls < 512 {
                std::thread::yield_now();
            } else {
                std::thread::sleep(Duration::from_micros(50));
                if t0.elapsed() > ctx.timeout {
                    eprintln!(
                        "error: rank {} of {}: {what} of {len} values (collective #{}) did not \
                         complete within {:.0} s: another rank has died or is stuck; aborting \
                         every rank",
                        ctx.rank,
                        ctx.size,
                        ctx.seq,
                        ctx.timeout.as_secs_f64()
                    );
                    abort_world(3);
                }
            }
        }
    }

    /// The element-wise sum of `buf` over every rank (a non-blocking all-reduce, polled by
    /// [`complete`] so a dead rank ends the job instead of hanging it).
    fn sum_all<T: Equivalence + Copy + Default>(
        world: &SimpleCommunicator,
        ctx: &Ctx,
        buf: &[T],
        what: &str,
    ) -> Vec<T> {
        let mut out = vec![T::default(); buf.len()];
        mpi::request::scope(|sc: &LocalScope<'_>| {
            let r = world.immediate_all_reduce_into(sc, buf, &mut out[..], SystemOperation::sum());
            complete(r, ctx, what, buf.len());
        });
        out
    }

    struct Ctx {
        rank: usize,
        size: usize,
        seq: u64,
        timeout: Duration,
    }

    fn serve(rx: Receiver<Job>, init: Sender<Result<(usize, usize), String>>, timeout: Duration) {
        let Some((universe, _level)) = mpi::initialize_with_threading(Threading::Multiple) else {
            let _ = init.send(Err("MPI was already initialised".into()));
            return;
        };
        let world: SimpleCommunicator = universe.world();
        let (rank, size) = (world.rank() as usize, world.size() as usize);
        let _ = init.send(Ok((rank, size)));
        let mut ctx = Ctx {
            rank,
            size,
            seq: 0,
            timeout,
        };
        while let Ok(job) = rx.recv() {
            ctx.seq += 1;
            match job {
                Job::ReduceF32(buf, reply) => {
                    let _ = reply.send(sum_all(&world, &ctx, &buf, "gradient all-reduce"));
                }
                Job::ReduceF64(buf, reply) => {
                    let what = "batch-norm statistics all-reduce";
                    let _ = reply.send(sum_all(&world, &ctx, &buf, what));
                }
                Job::GatherU64(v, reply) => {
                    let mut out = vec![0u64; size];
                    mpi::request::scope(|sc: &LocalScope<'_>| {
                        let r = world.immediate_all_gather_into(sc, &v, &mut out[..]);
                        complete(r, &ctx, "all-gather", 1);
                    });
                    let _ = reply.send(out);
                }
                Job::GatherF32(local, reply) => {
                    let mut counts = vec![0u64; size];
                    let n = local.len() as u64;
                    mpi::request::scope(|sc: &LocalScope<'_>| {
                        let r = world.immediate_all_gather_into(sc, &n, &mut counts[..]);
                        complete(r, &ctx, "all-gather of counts", 1);
                    });
                    let counts: Vec<i32> = counts.iter().map(|&c| c as i32).collect();
                    let displs: Vec<i32> = counts
                        .iter()
                        .scan(0, |acc, &c| {
                            let d = *acc;
                            *acc += c;
                            Some(d)
                        })
                        .collect();
                    let total: usize = counts.iter().map(|&c| c as usize).sum();
                    let mut all = vec![0.0f32; total];
                    {
                        let mut part = PartitionMut::new(&mut all[..], &counts[..], &displs[..]);
                        mpi::request::scope(|sc: &LocalScope<'_>| {
                            let r =
                                world.immediate_all_gather_varcount_into(sc, &local[..], &mut part);
                            complete(r, &ctx, "all-gather", local.len());
                        });
                    }
                    let out = counts
                        .iter()
                        .zip(&displs)
                        .map(|(&c, &d)| all[d as usize..(d + c) as usize].to_vec())
                        .collect();
                    let _ = reply.send(out);
                }
                Job::BroadcastF32(mut buf, reply) => {
                    let n = buf.len();
                    mpi::request::scope(|sc: &LocalScope<'_>| {
                        let r = world
                            .process_at_rank(0)
                            .immediate_broadcast_into(sc, &mut buf[..]);
                        complete(r, &ctx, "broadcast", n);
                    });
                    let _ = reply.send(buf);
                }
                Job::Barrier(reply) => {
                    let r = world.immediate_barrier();
                    complete(r, &ctx, "barrier", 0);
                    let _ = reply.send(());
                }
                Job::Stop => break,
            }
        }
        drop(world);
        drop::<Universe>(universe);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_cover_the_batch_in_order_with_sizes_within_one() {
        for m in 1..40 {
            for size in 1..=m.min(9) {
                let shards: Vec<_> = (0..size).map(|r| shard_range(m, r, size)).collect();
                assert_eq!(shards[0].start, 0);
                assert_eq!(shards[size - 1].end, m);
                for w in shards.windows(2) {
                    assert_eq!(w[0].end, w[1].start, "m {m} size {size}");
                }
                let lens: Vec<usize> = shards.iter().map(|s| s.len()).collect();
                let (lo, hi) = (lens.iter().min().unwrap(), lens.iter().max().unwrap());
                assert!(hi - lo <= 1 && *lo >= 1, "m {m} size {size}: {lens:?}");
            }
        }
    }

    #[test]
    fn weights_hash_sees_a_one_bit_change() {
        let mut p = ParamStore::new();
        let id = p.add("w", Tensor::from_vec(&[3], vec![1.0, 2.0, 3.0]), true);
        let h = weights_hash(&p, &[&[0.5]]);
        assert_eq!(h, weights_hash(&p, &[&[0.5]]));
        assert_ne!(h, weights_hash(&p, &[&[0.500_000_06]]));
        p.get_mut(id).data_mut()[1] = f32::from_bits(2.0f32.to_bits() ^ 1);
        assert_ne!(h, weights_hash(&p, &[&[0.5]]));
    }

    #[test]
    fn one_process_leaves_gradients_alone() {
        let mut p = ParamStore::new();
        let id = p.add("w", Tensor::zeros(&[2]), true);
        let mut s = GradSync::new(Arc::new(Local), 8);
        let mut g = s.gradients(&p);
        g.accumulate(id, Tensor::from_vec(&[2], vec![1.5, -2.0]));
        s.finish(&mut g, &p).unwrap();
        assert_eq!(g.get(id).unwrap().data(), &[1.5, -2.0]);
        assert!(check_same_weights(&Local, 7, "now").is_ok());
    }
}
