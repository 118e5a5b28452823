//! Two-way fork–join for the independent parts of one update, on a persistent helper thread.
//!
//! An update at the gyroscope's sizes lasts one or two milliseconds, so creating a thread for
//! each fork (tens of microseconds, a fresh stack to fault in) is a visible share of it. The
//! helper is a one-thread rayon pool made on first use: the caller runs one part and the helper
//! the other. Where no helper can be made the parts run one after the other; the results do not
//! depend on which happens, since each part is a pure function of its inputs.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::OnceLock;

use crate::error::{invalid, Result};

fn helper() -> Option<&'static rayon::ThreadPool> {
    static HELPER: OnceLock<Option<rayon::ThreadPool>> = OnceLock::new();
    HELPER
        .get_or_init(|| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(1)
                .thread_name(|_| "gyro-update-helper".into())
                .build()
                .map_err(|e| {
                    tracing::warn!("no helper thread for updates ({e}); forks run in turn")
                })
                .ok()
        })
        .as_ref()
}

/// Runs `here` on this thread and `there` on the helper at the same time and returns both
/// results; a panic in `there` becomes an error naming `what`.
pub fn fork<A, B>(
    what: &str,
    here: impl FnOnce() -> A + Send,
    there: impl FnOnce() -> Result<B> + Send,
) -> (A, Result<B>)
where
    A: Send,
    B: Send,
{
    let Some(pool) = helper() else {
        return (here(), there());
    };
    let mut far = None;
    let near = pool.in_place_scope(|scope| {
        let far = &mut far;
        scope.spawn(move |_| *far = Some(catch_unwind(AssertUnwindSafe(there))));
        here()
    });
    let far = match far {
        Some(Ok(result)) => result,
        Some(Err(_)) | None => Err(invalid(format!("{what} panicked"))),
    };
    (near, far)
}

#[cfg(test)]
mod tests {
    use super::*;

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
        let (a, b) = fork(
            "the failing part",
            || 1,
            || -> Result<()> { panic!("boom") },
        );
        assert_eq!(a, 1);
        assert!(b
            .unwrap_err()
            .to_string()
            .contains("the failing part panicked"));
    }
}
