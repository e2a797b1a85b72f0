//! Parallel passes of the sample NLP.
//!
//! Given v, the stages are independent: stage s propagates its samples from its own decision
//! block (stage 0 from x₀) and writes only its own outputs (its gradient block, the Jacobian
//! group of step s + 1, its diagonal Hessian block, its kernel data), and inside a stage the
//! evaluations of f̂ and of the decoder are independent too. Every sum across stages is
//! formed after a pass, in stage order. So a pass can run its items (the model evaluations
//! of all stages, then the stages' own work) on several threads and the results are bitwise
//! the same for any number of threads. Items of model calls balance the paper's horizon of
//! one small and three equal stages, which whole stages on two threads could not (measured
//! in `benches/ocp.rs`: GEM's eval_all on two threads 0.58–0.62 of one thread's, against
//! 0.63–0.70 with whole stages).
//!
//! How: the calling thread and `n − 1` helper threads take items from a shared counter
//! until none is left (self-scheduling). The caller never waits for a helper to *start*,
//! only for the stages a helper has taken, so a pass is never slower than on one thread
//! by more than the hand-off (a few atomic operations and, for a parked helper, one
//! `unpark`). A helper spins for [`SPIN`] after its last stage, so the passes of one
//! evaluation find it awake, and then parks. Measured on the engine's GEM-SMPC NLP on two
//! cores (docs/controllers.md, "Evaluation threads"): a pool whose caller blocks until the
//! workers have run everything (rayon's `install`) gained nothing once IPOPT's 0.5 ms of
//! work separated the evaluations; a helper spinning through a whole solve (2 ms) made
//! IPOPT's own time longer; 50 µs kept the evaluation's gain.
//!
//! Why stages and not a parallel GEMM: the products are small (tens of samples, widths of
//! tens), far below the size where splitting one product pays for the hand-off.

use std::cell::UnsafeCell;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering::SeqCst};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::{Error, Result};

/// How long a helper spins for the next pass before it parks: the passes of one
/// evaluation follow each other within microseconds; IPOPT's own work between
/// evaluations (hundreds of microseconds) is left to a parked helper (module doc).
pub const SPIN: Duration = Duration::from_micros(50);

/// The work of one pass: `call(i)` for every i < n, each i claimed by exactly one thread.
#[derive(Clone, Copy)]
struct Job {
    /// Type-erased `&(dyn Fn(usize) + Sync)`, valid while the pass runs (see `Shared::gen`).
    call: *const (dyn Fn(usize) + Sync),
    n: usize,
}

/// What the caller and the helpers share.
struct Shared {
    /// The pass's number, bumped to publish a job and bumped again to close it. A helper
    /// enters a pass (`inside`) only while its number is current, and the caller returns
    /// only once no helper is inside: so no helper touches a job after its pass.
    gen: AtomicU64,
    /// The current job; written by the caller only while no helper is inside.
    job: UnsafeCell<Job>,
    /// Next index to claim.
    next: AtomicUsize,
    /// Indices finished.
    done: AtomicUsize,
    /// Helpers inside the current pass.
    inside: AtomicUsize,
    /// Helpers about to park or parked.
    sleeping: AtomicUsize,
    /// Whether a call panicked in this pass.
    panicked: AtomicBool,
    stop: AtomicBool,
}

// SAFETY: `job` is written only by the caller while no helper is inside a pass and read by
// helpers only inside one (the protocol of `gen`/`inside`); the job's pointee is Sync.
unsafe impl Sync for Shared {}
unsafe impl Send for Shared {}

fn nothing(_: usize) {}

impl Shared {
    /// No job, no helper inside.
    fn new() -> Self {
        let noop: &'static (dyn Fn(usize) + Sync) = &nothing;
        Shared {
            gen: AtomicU64::new(0),
            job: UnsafeCell::new(Job { call: noop, n: 0 }),
            next: AtomicUsize::new(0),
            done: AtomicUsize::new(0),
            inside: AtomicUsize::new(0),
            sleeping: AtomicUsize::new(0),
            panicked: AtomicBool::new(false),
            stop: AtomicBool::new(false),
        }
    }

    /// Claims and runs indices of `job` until none is left.
    fn work(&self, job: Job) {
        loop {
            let i = self.next.fetch_add(1, SeqCst);
            if i >= job.n {
                return;
            }
            // SAFETY: the pass is open (caller: it is running it; helper: it is inside).
            let f = unsafe { &*job.call };
            if catch_unwind(AssertUnwindSafe(|| f(i))).is_err() {
                self.panicked.store(true, SeqCst);
            }
            self.done.fetch_add(1, SeqCst);
        }
    }

    fn helper(&self) {
        let mut seen = self.gen.load(SeqCst);
        let mut idle = Instant::now();
        loop {
            if self.stop.load(SeqCst) {
                return;
            }
            let g = self.gen.load(SeqCst);
            if g != seen && g % 2 == 1 {
                // An open pass: enter, and check it is still open.
                self.inside.fetch_add(1, SeqCst);
                if self.gen.load(SeqCst) == g {
                    // SAFETY: inside an open pass the caller does not write the job.
                    let job = unsafe { *self.job.get() };
                    self.work(job);
                }
                self.inside.fetch_sub(1, SeqCst);
                seen = g;
                idle = Instant::now();
                continue;
            }
            if idle.elapsed() < SPIN {
                std::hint::spin_loop();
                continue;
            }
            self.sleeping.fetch_add(1, SeqCst);
            let g2 = self.gen.load(SeqCst);
            if g2 == g && !self.stop.load(SeqCst) {
                std::thread::park();
            }
            self.sleeping.fetch_sub(1, SeqCst);
            idle = Instant::now();
        }
    }
}

/// The threads of one NLP's passes.
pub(super) struct Lanes {
    shared: Arc<Shared>,
    helpers: Vec<JoinHandle<()>>,
}

impl Lanes {
    /// Every pass on the calling thread.
    pub fn one() -> Self {
        Lanes {
            shared: Arc::new(Shared::new()),
            helpers: Vec::new(),
        }
    }

    /// `n` threads, the calling one and n − 1 helpers (1 ≤ n ≤ `max`, the number of
    /// stages).
    ///
    /// # Errors
    /// [`Error::InvalidArgument`] for n = 0 or n above `max`, or when the operating system
    /// refuses the threads.
    pub fn new(n: usize, max: usize) -> Result<Self> {
        if n == 0 || n > max {
            return Err(Error::InvalidArgument(format!(
                "threads: between 1 and the number of stages ({max}), got {n}"
            )));
        }
        Lanes::with_helpers(n - 1)
    }

    fn with_helpers(k: usize) -> Result<Self> {
        let mut lanes = Lanes::one();
        for h in 0..k {
            let sh = Arc::clone(&lanes.shared);
            let t = std::thread::Builder::new()
                .name(format!("gemsmpc-lane-{}", h + 1))
                .spawn(move || sh.helper())
                .map_err(|e| {
                    Error::InvalidArgument(format!("threads: cannot start {}: {e}", k + 1))
                })?;
            lanes.helpers.push(t); // on an error, Drop stops the ones started
        }
        Ok(lanes)
    }

    /// Number of threads.
    pub fn count(&self) -> usize {
        self.helpers.len() + 1
    }

    /// Runs `f(item)` for every item, on this thread and the helpers.
    /// Returns the error of the lowest-numbered item that failed; a panic in `f` is an
    /// [`Error::Numerical`].
    pub fn run<T, F>(&self, items: &mut [T], f: F) -> Result<()>
    where
        T: Send,
        F: Fn(&mut T) -> Result<()> + Sync,
    {
        if self.helpers.is_empty() {
            // As a plain loop: stop at the first error.
            return items.iter_mut().try_for_each(&f);
        }
        let n = items.len();
        let mut results: Vec<Result<()>> = (0..n).map(|_| Ok(())).collect();
        let (ip, rp) = (Ptr(items.as_mut_ptr()), Ptr(results.as_mut_ptr()));
        let call = |i: usize| {
            // SAFETY: each i < n is claimed by exactly one thread (`next`), and `items`
            // and `results` outlive the pass (run returns after it is closed).
            let (it, res) = unsafe { (&mut *ip.at(i), &mut *rp.at(i)) };
            *res = f(it);
        };
        let call: &(dyn Fn(usize) + Sync) = &call;
        let sh = &*self.shared;
        // Open the pass. No helper is inside (the last pass waited for them).
        // SAFETY: the pointer is used only while this pass is open; the lifetime is erased
        // to store it, and the pass is closed before `call` goes out of scope.
        let erased: *const (dyn Fn(usize) + Sync + 'static) = unsafe { std::mem::transmute(call) };
        unsafe {
            *sh.job.get() = Job { call: erased, n };
        }
        sh.next.store(0, SeqCst);
        sh.done.store(0, SeqCst);
        sh.panicked.store(false, SeqCst);
        let open = sh.gen.fetch_add(1, SeqCst) + 1; // odd: open
        debug_assert_eq!(open % 2, 1);
        if sh.sleeping.load(SeqCst) > 0 {
            for t in &self.helpers {
                t.thread().unpark();
            }
        }
        sh.work(Job { call: erased, n });
        wait_until(|| sh.done.load(SeqCst) >= n);
        // Close the pass and wait for every helper that entered it to leave.
        sh.gen.fetch_add(1, SeqCst);
        wait_until(|| sh.inside.load(SeqCst) == 0);
        if sh.panicked.load(SeqCst) {
            return Err(Error::Numerical(
                "a stage of the NLP evaluation panicked".to_string(),
            ));
        }
        results.into_iter().collect()
    }
}

/// Waits for `done()`: spinning for [`SPIN`], then yielding the core at every check. The
/// caller waits only for items a helper has taken, so the wait is short while the helper
/// runs; when the cores are oversubscribed (other processes, other NLPs' threads) the
/// helper may be waiting for a core, and a caller that kept spinning would hold the core it
/// needs.
fn wait_until(done: impl Fn() -> bool) {
    let start = Instant::now();
    while !done() {
        if start.elapsed() < SPIN {
            std::hint::spin_loop();
        } else {
            std::thread::yield_now();
        }
    }
}

impl Drop for Lanes {
    fn drop(&mut self) {
        self.shared.stop.store(true, SeqCst);
        for t in self.helpers.drain(..) {
            t.thread().unpark();
            let _ = t.join();
        }
    }
}

/// A raw pointer that may cross threads (the claims make each element's use exclusive).
struct Ptr<T>(*mut T);
impl<T> Clone for Ptr<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for Ptr<T> {}
// SAFETY: see `Lanes::run`: each element is used by one thread at a time.
unsafe impl<T: Send> Sync for Ptr<T> {}
unsafe impl<T: Send> Send for Ptr<T> {}
impl<T> Ptr<T> {
    /// Element i (i < the slice's length).
    fn at(self, i: usize) -> *mut T {
        // SAFETY: callers pass i < n, the length of the slice the pointer came from.
        unsafe { self.0.add(i) }
    }
}

/// `buf` cut into consecutive pieces of the given lengths (their sum at most `buf.len()`).
pub(super) fn chop(mut buf: &mut [f64], lens: impl IntoIterator<Item = usize>) -> Vec<&mut [f64]> {
    let mut out = Vec::new();
    for l in lens {
        let (head, tail) = std::mem::take(&mut buf).split_at_mut(l);
        out.push(head);
        buf = tail;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lanes_run_every_item_once_and_report_the_first_error() {
        for n in [1, 2, 3] {
            let lanes = Lanes::new(n, 9).expect("lanes");
            assert_eq!(lanes.count(), n);
            for round in 0..200 {
                let mut items: Vec<(usize, usize)> = (0..9).map(|i| (i, 0)).collect();
                lanes
                    .run(&mut items, |it| {
                        it.1 += it.0 * 10 + 1;
                        Ok(())
                    })
                    .expect("run");
                assert!(items.iter().all(|&(i, v)| v == 10 * i + 1), "round {round}");
            }
            let mut items: Vec<(usize, usize)> = (0..9).map(|i| (i, 0)).collect();
            let err = lanes
                .run(&mut items, |it| {
                    if it.0 >= 3 {
                        Err(Error::InvalidArgument(format!("stage {}", it.0)))
                    } else {
                        Ok(())
                    }
                })
                .expect_err("stages 3.. fail");
            assert!(err.to_string().contains("stage 3"), "{err}");
        }
    }

    #[test]
    fn a_parked_helper_is_woken_and_a_panic_is_an_error() {
        let lanes = Lanes::new(2, 4).expect("lanes");
        std::thread::sleep(SPIN * 3); // the helper parks
        let mut items = vec![0usize; 4];
        lanes
            .run(&mut items, |x| {
                *x += 1;
                Ok(())
            })
            .expect("run");
        assert_eq!(items, vec![1; 4]);
        let err = lanes
            .run(&mut items, |x| {
                if *x == 1 {
                    panic!("boom");
                }
                Ok(())
            })
            .expect_err("a panic");
        assert!(matches!(err, Error::Numerical(_)), "{err}");
        // the lanes still work after it
        lanes
            .run(&mut items, |x| {
                *x = 7;
                Ok(())
            })
            .expect("run");
        assert_eq!(items, vec![7; 4]);
    }

    #[test]
    fn bad_thread_counts_are_refused() {
        assert!(Lanes::new(0, 4).is_err());
        assert!(Lanes::new(5, 4).is_err());
        assert_eq!(Lanes::new(1, 4).expect("one").count(), 1);
    }

    #[test]
    fn chop_cuts_consecutive_pieces() {
        let mut v: Vec<f64> = (0..6).map(f64::from).collect();
        let parts = chop(&mut v, [1, 3, 2]);
        assert_eq!(parts.len(), 3);
        assert_eq!(parts[1], &[1.0, 2.0, 3.0]);
        assert_eq!(parts[2], &[4.0, 5.0]);
    }
}
