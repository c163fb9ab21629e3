//! Running a whole command on a worker of the rayon pool, with the other workers kept awake.
//!
//! A parallel loop started from a thread outside the pool is injected into the pool's queue
//! while the caller sleeps on a latch: every loop then costs a wake-up of a worker and one of
//! the caller (on a VM each is an inter-processor interrupt and a reschedule). A training step
//! runs about a thousand such loops. Started from a worker, a loop begins on that worker's own
//! deque at once and only the other workers are woken to steal. Measured on the 2-core Xeon
//! (ResNet34, 64×85, batch 32, `perf stat` over `lieposenet bench --steps 8`): context
//! switches 31 400 → 8 200, CPU time 12.7 → 11.0 s, wall time 7.2 → 6.1 s.
//!
//! A worker that waits for another thread must not simply block: that thread may itself have
//! injected rayon work (the loader decodes batches with a parallel loop) which, on a one-thread
//! pool, only the waiting worker could run. `recv` and [`join`] run pending pool jobs while
//! they wait.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, RecvError, RecvTimeoutError, TryRecvError};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

/// How long a waiting worker sleeps between looks for pool work.
const NAP: Duration = Duration::from_micros(200);

/// Runs `f` on a worker of the current (global) rayon pool and returns its result; panics
/// propagate. On a worker already, runs it in place. Meanwhile the other workers are kept
/// awake (`KeepAwake`).
pub fn run<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    if rayon::current_thread_index().is_some() {
        return f();
    }
    rayon::scope(|_| {
        let _awake = KeepAwake::start();
        f()
    })
}

/// While alive, the pool's other workers look for work continuously instead of going to sleep
/// a few tens of microseconds after their last job (rayon's rule), which made most of a
/// training step's ~800 parallel loops start with a futex wake-up and, on a VM, an
/// inter-processor interrupt. As OpenMP runtimes do by default, idle workers spin; between
/// looks they yield the core to any other runnable thread (the loader). Started from a worker,
/// one spinning job per other worker; a spinner that lands on the starting worker itself (it
/// would spin inside that worker's own stack) returns at once.
pub(crate) struct KeepAwake {
    stop: Arc<AtomicBool>,
}

impl KeepAwake {
    pub fn start() -> KeepAwake {
        let stop = Arc::new(AtomicBool::new(false));
        if let Some(me) = rayon::current_thread_index() {
            for _ in 1..rayon::current_num_threads() {
                let stop = Arc::clone(&stop);
                rayon::spawn(move || {
                    if rayon::current_thread_index() == Some(me) {
                        return;
                    }
                    SPINNING.fetch_add(1, Ordering::Relaxed);
                    let _count = Decrement;
                    while !stop.load(Ordering::Relaxed) {
                        if !help() {
                            for _ in 0..64 {
                                std::hint::spin_loop();
                            }
                            std::thread::yield_now();
                        }
                    }
                });
            }
        }
        KeepAwake { stop }
    }
}

/// Spinners running now (for tests).
static SPINNING: AtomicUsize = AtomicUsize::new(0);

struct Decrement;

impl Drop for Decrement {
    fn drop(&mut self) {
        SPINNING.fetch_sub(1, Ordering::Relaxed);
    }
}

impl Drop for KeepAwake {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

/// Runs one pending job of the current pool, if there is one; false when idle or outside a
/// pool.
fn help() -> bool {
    rayon::current_thread_index().is_some()
        && matches!(rayon::yield_now(), Some(rayon::Yield::Executed))
}

/// `rx.recv()`, running pool jobs while nothing has arrived (on a rayon worker).
pub(crate) fn recv<T>(rx: &Receiver<T>) -> Result<T, RecvError> {
    if rayon::current_thread_index().is_none() {
        return rx.recv();
    }
    loop {
        match rx.try_recv() {
            Ok(v) => return Ok(v),
            Err(TryRecvError::Disconnected) => return Err(RecvError),
            Err(TryRecvError::Empty) => {}
        }
        if help() {
            continue;
        }
        match rx.recv_timeout(NAP) {
            Ok(v) => return Ok(v),
            Err(RecvTimeoutError::Disconnected) => return Err(RecvError),
            Err(RecvTimeoutError::Timeout) => {}
        }
    }
}

/// `h.join()`, running pool jobs until the thread has finished (on a rayon worker).
pub fn join<T>(h: JoinHandle<T>) -> std::thread::Result<T> {
    if rayon::current_thread_index().is_some() {
        while !h.is_finished() {
            if !help() {
                std::thread::sleep(NAP);
            }
        }
    }
    h.join()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rayon::prelude::*;

    /// On a one-thread pool, its only worker waits for a thread whose parallel loop needs that
    /// pool: it gets its answer (it runs the loop itself) instead of deadlocking.
    #[test]
    fn a_waiting_worker_runs_the_work_it_waits_for() {
        let pool = Arc::new(
            rayon::ThreadPoolBuilder::new()
                .num_threads(1)
                .build()
                .unwrap(),
        );
        let p2 = Arc::clone(&pool);
        let got = pool.install(move || {
            let (tx, rx) = std::sync::mpsc::channel();
            let h = std::thread::spawn(move || {
                // From outside the pool: injected, and waited for by this thread.
                let s: u64 = p2.install(|| (0..1000u64).into_par_iter().sum());
                tx.send(s).unwrap();
                let s2: u64 = p2.install(|| (0..10u64).into_par_iter().sum());
                s2
            });
            let a = recv(&rx).unwrap();
            let b = join(h).unwrap();
            (a, b)
        });
        assert_eq!(got, (499_500, 45));
    }

    /// With the other workers kept awake, parallel loops still finish (the spinner runs the
    /// stolen halves), and every spinner ends soon after the guard is dropped.
    #[test]
    fn kept_awake_workers_do_the_work_and_stop() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        let s = pool.install(|| {
            let awake = KeepAwake::start();
            let t0 = std::time::Instant::now();
            while SPINNING.load(Ordering::Relaxed) == 0 && t0.elapsed().as_secs() < 5 {
                std::thread::yield_now();
            }
            assert!(SPINNING.load(Ordering::Relaxed) > 0, "no spinner started");
            let s: u64 = (0..100_000u64).into_par_iter().sum();
            drop(awake);
            s
        });
        assert_eq!(s, 4_999_950_000);
        let t0 = std::time::Instant::now();
        while SPINNING.load(Ordering::Relaxed) > 0 {
            assert!(t0.elapsed().as_secs() < 5, "spinners still running");
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    /// `run` executes on a worker, and returns what the closure returns.
    #[test]
    fn run_executes_on_a_worker() {
        assert!(rayon::current_thread_index().is_none());
        let on_worker = run(|| rayon::current_thread_index().is_some());
        assert!(on_worker);
    }
}
