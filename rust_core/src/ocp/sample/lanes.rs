//! Parallel passes of the sample NLP.
//!
//! Given v, the stages are independent: stage s propagates its samples from its own decision
//! block (stage 0 from x₀) and writes only its own outputs (its gradient block, the Jacobian
//! group of step s + 1, its diagonal Hessian block, its kernel data); inside a stage the
//! evaluations of f̂ and of the decoder are independent too. Every sum across stages is
//! formed after a pass, in stage order, and every model evaluation computes each sample's
//! numbers the same way whichever thread runs it. So a pass can run its stages as tasks,
//! each forking its two model evaluations ([`fork`]), on a small thread pool, and the
//! results are bitwise the same for any number of threads.
//!
//! Why tasks of stages and model calls, and not a parallel GEMM: the products are small
//! (tens of samples, widths of tens), far below the size where splitting one product pays
//! for the hand-off; and the paper's horizon has three equal stages and a small one, which
//! two threads cannot share evenly by whole stages. Work stealing balances the tasks.

use crate::{Error, Result};

/// The threads of one NLP's passes.
pub(super) struct Lanes {
    /// The pool (None: one thread, the calling one).
    pool: Option<rayon::ThreadPool>,
}

impl Lanes {
    /// Every pass on the calling thread.
    pub fn one() -> Self {
        Lanes { pool: None }
    }

    /// `n` threads (1 ≤ n ≤ `max`, the number of stages).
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
        if n == 1 {
            return Ok(Lanes::one());
        }
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .thread_name(|k| format!("gemsmpc-lane-{k}"))
            .build()
            .map_err(|e| Error::InvalidArgument(format!("threads: cannot start {n}: {e}")))?;
        Ok(Lanes { pool: Some(pool) })
    }

    /// Number of threads.
    pub fn count(&self) -> usize {
        self.pool.as_ref().map_or(1, |p| p.current_num_threads())
    }

    /// Runs `f(item, par)` for every item (one per stage); `par` says whether `f` runs on
    /// the pool (then [`fork`] with it runs its two closures in parallel). Returns the error
    /// of the lowest-numbered item that failed.
    pub fn run<T, F>(&self, items: &mut [T], f: F) -> Result<()>
    where
        T: Send,
        F: Fn(&mut T, bool) -> Result<()> + Sync,
    {
        let Some(pool) = &self.pool else {
            // As the loop it replaces: stop at the first error.
            return items.iter_mut().try_for_each(|it| f(it, false));
        };
        let mut results: Vec<Result<()>> = (0..items.len()).map(|_| Ok(())).collect();
        let f = &f;
        pool.install(|| {
            rayon::scope(|scope| {
                for (it, res) in items.iter_mut().zip(results.iter_mut()) {
                    scope.spawn(move |_| *res = f(it, true));
                }
            })
        });
        results.into_iter().collect()
    }
}

/// `(a(), b())`, in parallel on the current pool when `par` (inside [`Lanes::run`]).
pub(super) fn fork<A, B, RA, RB>(par: bool, a: A, b: B) -> (RA, RB)
where
    A: FnOnce() -> RA + Send,
    B: FnOnce() -> RB + Send,
    RA: Send,
    RB: Send,
{
    if par {
        rayon::join(a, b)
    } else {
        (a(), b())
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
            let mut items: Vec<(usize, usize)> = (0..9).map(|i| (i, 0)).collect();
            lanes
                .run(&mut items, |it, par| {
                    assert_eq!(par, n > 1);
                    let (x, y) = fork(par, || it.0 * 10, || 1);
                    it.1 += x + y;
                    Ok(())
                })
                .expect("run");
            assert!(items.iter().all(|&(i, v)| v == 10 * i + 1));
            let err = lanes
                .run(&mut items, |it, _| {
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
