//! Two-way fork–join for the independent parts of one update, on a persistent helper thread.
//!
//! An update at the gyroscope's sizes lasts a fraction of a millisecond to a few, so the fork's
//! own latency counts. A thread per fork costs tens of microseconds (and a fresh stack to fault
//! in). A sleeping pool thread costs ≈ 25 µs to wake, and as much again to wake the caller when
//! its part ends first: on the 2-vCPU machines here a rayon fork of two 100 µs parts took 150 µs,
//! and a rayon helper that kept polling still put the caller to sleep on its scope's latch about
//! once per update. So the helper is a thread of our own, made on first use, that after each part
//! lingers for [`LINGER`] polling for the next one (yielding its core to any other runnable
//! thread) before it parks, and the caller spins for at most [`SPIN`] for the helper's part
//! before it parks: a fork costs 1–3 µs when forks follow each other, as within an update and
//! between back-to-back updates.
//!
//! One fork at a time uses the helper; a fork that finds it busy (another run's update, or a
//! fork inside a forked part) runs its parts one after the other, as does every fork in a process
//! that may use one core only (affinity or a cgroup quota: a second thread there would only take
//! turns with the first, and spinning would steal its turns) or where no helper thread can be
//! made. A caller whose part ends before the helper has taken its job (the helper's core busy
//! with another thread, or its vCPU descheduled) takes the job back and runs it itself. The
//! results do not depend on which happens, since each part is a pure function of its inputs.

use std::panic::{catch_unwind, resume_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Mutex, OnceLock};
use std::thread::{self, Thread};
use std::time::{Duration, Instant};

use crate::error::{invalid, Result};

/// How long the helper keeps polling for work after a part: longer than the serial stretches
/// between an update's forks and between updates that follow each other, short enough that an
/// idle learner gives its core back (to the simulator's threads) within a millisecond.
const LINGER: Duration = Duration::from_micros(500);
/// How long the caller spins for the helper's part before it parks.
const SPIN: Duration = Duration::from_millis(2);
/// Polls between looks at the clock, at each yield of the lingering helper: reading the clock
/// and yielding are system calls or close to them on a VM, and a spinning vCPU that makes them
/// takes more from its sibling than one that pauses.
const POLLS_PER_CHECK: u32 = 64;

/// A part handed to the helper: it runs `run` and then wakes `caller`.
struct Job {
    run: Box<dyn FnOnce() + Send + 'static>,
    caller: Thread,
}

struct Helper {
    thread: Thread,
    /// Claimed by the fork that uses the helper (one at a time).
    busy: AtomicBool,
    /// A job is in `job` (polled while lingering; the mutex is taken only to hand it over).
    pending: AtomicBool,
    job: Mutex<Option<Job>>,
    /// The claimed fork's part has run (its result written) and is dropped.
    done: AtomicBool,
}

impl Helper {
    /// The handed-over job, for whichever of the helper and the caller cleared `pending`.
    fn take_job(&self) -> Option<Job> {
        self.job
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
            .take()
    }
}

fn helper() -> Option<&'static Helper> {
    static HELPER: OnceLock<Option<&'static Helper>> = OnceLock::new();
    *HELPER.get_or_init(|| {
        if thread::available_parallelism().map_or(1, |n| n.get()) < 2 {
            tracing::debug!("one core available: forks run their parts in turn");
            return None;
        }
        let (tx, rx) = std::sync::mpsc::channel::<&'static Helper>();
        let spawned = thread::Builder::new()
            .name("gyro-update-helper".into())
            .spawn(move || {
                if let Ok(helper) = rx.recv() {
                    serve(helper);
                }
            });
        match spawned {
            Ok(handle) => {
                let helper: &'static Helper = Box::leak(Box::new(Helper {
                    thread: handle.thread().clone(),
                    busy: AtomicBool::new(false),
                    pending: AtomicBool::new(false),
                    job: Mutex::new(None),
                    done: AtomicBool::new(false),
                }));
                tx.send(helper).ok().map(|_| helper)
            }
            Err(e) => {
                tracing::warn!("no helper thread for updates ({e}); forks run in turn");
                None
            }
        }
    })
}

/// The helper's loop: run each job as it comes, linger, park.
fn serve(helper: &'static Helper) {
    let mut idle_since = Instant::now();
    let mut polls = 0u32;
    loop {
        polls = polls.wrapping_add(1);
        // A load before the swap: polling reads the line, only a job's arrival writes it.
        if helper.pending.load(Ordering::Relaxed) && helper.pending.swap(false, Ordering::Acquire) {
            if let Some(Job { run, caller }) = helper.take_job() {
                // `run` catches its part's panic, and is consumed here: nothing of the fork's
                // frame is touched after `done`.
                run();
                helper.done.store(true, Ordering::Release);
                caller.unpark();
            }
            idle_since = Instant::now();
        } else if !polls.is_multiple_of(POLLS_PER_CHECK) {
            std::hint::spin_loop();
        } else if idle_since.elapsed() < LINGER {
            thread::yield_now();
        } else {
            // A job handed over after the check above leaves an unpark token: park returns.
            thread::park();
            idle_since = Instant::now();
        }
    }
}

/// Runs `here` on this thread and `there` on the helper at the same time and returns both
/// results; a panic in `there` becomes an error naming `what` (one in `here` is resumed once
/// `there` has finished).
pub fn fork<A, B>(
    what: &str,
    here: impl FnOnce() -> A + Send,
    there: impl FnOnce() -> Result<B> + Send,
) -> (A, Result<B>)
where
    A: Send,
    B: Send,
{
    let helper = match helper() {
        Some(h)
            if h.busy
                .compare_exchange(false, true, Ordering::Acquire, Ordering::Relaxed)
                .is_ok() =>
        {
            h
        }
        _ => return in_turn(what, here, there),
    };
    let mut far: Option<thread::Result<Result<B>>> = None;
    {
        let slot = &mut far;
        let run: Box<dyn FnOnce() + Send + '_> =
            Box::new(move || *slot = Some(catch_unwind(AssertUnwindSafe(there))));
        // SAFETY: the job borrows `far` and what `there` borrows, all of which outlive this call:
        // the fork does not return or unwind before the job has run and been dropped, by the
        // helper or by this thread taking it back (`done`, set after `run` is consumed, is
        // awaited below whatever `here` does), and the job cannot unwind (it catches its part's
        // panic).
        let run: Box<dyn FnOnce() + Send + 'static> = unsafe { std::mem::transmute(run) };
        helper.done.store(false, Ordering::Relaxed);
        *helper
            .job
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner()) = Some(Job {
            run,
            caller: thread::current(),
        });
        helper.pending.store(true, Ordering::Release);
        helper.thread.unpark();
    }
    let near = catch_unwind(AssertUnwindSafe(here));
    // Exactly one of the helper and this thread clears `pending` and so takes the job.
    if helper.pending.swap(false, Ordering::Acquire) {
        if let Some(Job { run, .. }) = helper.take_job() {
            run();
        }
        helper.done.store(true, Ordering::Release);
    }
    let started = Instant::now();
    let mut polls = 0u32;
    while !helper.done.load(Ordering::Acquire) {
        polls = polls.wrapping_add(1);
        if !polls.is_multiple_of(POLLS_PER_CHECK) || started.elapsed() < SPIN {
            std::hint::spin_loop();
        } else {
            // The helper unparks this thread after `done`; a stale token only costs a loop.
            thread::park();
        }
    }
    helper.busy.store(false, Ordering::Release);
    joined(what, near, far)
}

/// The fork without the helper, with the same outcome: both parts run (`there` after a panic in
/// `here` too), a panic in `there` is an error, one in `here` is resumed last.
fn in_turn<A, B>(
    what: &str,
    here: impl FnOnce() -> A,
    there: impl FnOnce() -> Result<B>,
) -> (A, Result<B>) {
    let near = catch_unwind(AssertUnwindSafe(here));
    let far = catch_unwind(AssertUnwindSafe(there));
    joined(what, near, Some(far))
}

fn joined<A, B>(
    what: &str,
    near: thread::Result<A>,
    far: Option<thread::Result<Result<B>>>,
) -> (A, Result<B>) {
    let near = near.unwrap_or_else(|panic| resume_unwind(panic));
    let far = match far {
        Some(Ok(result)) => result,
        Some(Err(_)) | None => Err(invalid(format!("{what} panicked"))),
    };
    (near, far)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicUsize;

    #[test]
    fn both_parts_run_and_a_panic_is_an_error() {
        let (a, b) = fork("the sum", || 2 + 2, || Ok(3 * 3));
        assert_eq!((a, b.unwrap()), (4, 9));
        let data = vec![1.0f64; 1000];
        let (a, b) = fork(
            "the halves",
            || data[..500].iter().sum::<f64>(),
            || Ok(data[500..].iter().sum::<f64>()),
        );
        assert_eq!(a + b.unwrap(), 1000.0);
        a_panic_in_there_is_an_error(fork);
    }

    type TwoWay = fn(&str, fn() -> i32, fn() -> Result<()>) -> (i32, Result<()>);

    fn a_panic_in_there_is_an_error(two_way: TwoWay) {
        let (a, b) = two_way("the failing part", || 1, || panic!("boom"));
        assert_eq!(a, 1);
        assert!(b
            .unwrap_err()
            .to_string()
            .contains("the failing part panicked"));
    }

    /// The parts run at the same time on two threads: each waits for the other to start.
    #[test]
    fn the_parts_run_concurrently() {
        if thread::available_parallelism().map_or(1, |n| n.get()) < 2 {
            return; // forks run in turn by design
        }
        let started = AtomicUsize::new(0);
        let meet = || {
            started.fetch_add(1, Ordering::SeqCst);
            let t = Instant::now();
            while started.load(Ordering::SeqCst) < 2 {
                if t.elapsed() > Duration::from_secs(1) {
                    return None;
                }
                std::hint::spin_loop();
            }
            Some(thread::current().id())
        };
        // A concurrent test's fork may hold the helper: then the parts run in turn and the first
        // gives up waiting. Try until one fork gets the helper.
        for _ in 0..20 {
            started.store(0, Ordering::SeqCst);
            let (near, far) = fork("meeting", meet, || Ok(meet()));
            if let (Some(near), Some(far)) = (near, far.unwrap()) {
                assert_ne!(near, far);
                return;
            }
        }
        panic!("the parts never ran at the same time");
    }

    /// A panic in `here` waits for `there` (which borrows the caller's data) before unwinding.
    #[test]
    fn a_panic_here_waits_for_there() {
        let finished = AtomicBool::new(false);
        let caught = catch_unwind(AssertUnwindSafe(|| {
            fork(
                "the slow part",
                || -> () { panic!("here fails") },
                || {
                    thread::sleep(Duration::from_millis(20));
                    finished.store(true, Ordering::SeqCst);
                    Ok(())
                },
            )
        }));
        assert!(caught.is_err());
        assert!(finished.load(Ordering::SeqCst));
    }

    /// Without the helper the outcome is the same: `there` runs after a panic in `here`, and a
    /// panic in `there` is an error.
    #[test]
    fn in_turn_has_the_forks_outcome() {
        let finished = AtomicBool::new(false);
        let caught = catch_unwind(AssertUnwindSafe(|| {
            in_turn(
                "the second part",
                || -> () { panic!("here fails") },
                || {
                    finished.store(true, Ordering::SeqCst);
                    Ok(())
                },
            )
        }));
        assert!(caught.is_err());
        assert!(finished.load(Ordering::SeqCst));
        a_panic_in_there_is_an_error(in_turn);
    }

    /// Forks from many threads at once, and forks inside forked parts, all give their results
    /// (whoever finds the helper busy runs its parts in turn).
    #[test]
    fn concurrent_and_nested_forks_give_their_results() {
        thread::scope(|s| {
            for t in 0..4u64 {
                s.spawn(move || {
                    for i in 0..500u64 {
                        let (a, b) = fork(
                            "outer",
                            || {
                                let (x, y) = fork("inner", || t * i, || Ok(i + 1));
                                x + y.unwrap()
                            },
                            || {
                                let (x, y) = fork("inner", || 2 * i, || Ok(t));
                                Ok(x + y.unwrap())
                            },
                        );
                        assert_eq!(a + b.unwrap(), t * i + i + 1 + 2 * i + t);
                    }
                });
            }
        });
    }
}
