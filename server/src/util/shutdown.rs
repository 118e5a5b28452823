//! Graceful stop, the same for every server: the process signals ([`signal`]), a stop signal
//! several servers share ([`stop_channel`]), and [`stop_and_wait`], which runs a server until
//! it is asked to stop and then gives its open calls a grace period. The gRPC servers (sim and
//! learner) and the HTTP server all stop this way.

use std::future::Future;
use std::time::Duration;

use tokio::sync::watch;

/// Completes on Ctrl-C or (on Unix) SIGTERM.
pub async fn signal() {
    let ctrl_c = async {
        if let Err(e) = tokio::signal::ctrl_c().await {
            tracing::warn!("cannot listen for Ctrl-C: {e}");
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let terminate = async {
        use tokio::signal::unix::{signal, SignalKind};
        match signal(SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(e) => {
                tracing::warn!("cannot listen for SIGTERM: {e}");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {}
        _ = terminate => {}
    }
}

/// Asks every [`StopSignal`] of its channel to stop (once; later calls change nothing).
pub struct StopSender(watch::Sender<bool>);

impl StopSender {
    pub fn stop(&self) {
        self.0.send_replace(true);
    }
}

/// "Stop now", shared by several servers: clone it for each, and hand each [`StopSignal::wait`]
/// as its graceful-shutdown future (tonic's `serve_with_incoming_shutdown`, axum's
/// `with_graceful_shutdown`).
#[derive(Clone)]
pub struct StopSignal(watch::Receiver<bool>);

impl StopSignal {
    /// Completes once the stop was asked (at once if it already was). A dropped sender counts
    /// as a stop.
    pub async fn wait(mut self) {
        let _ = self.0.wait_for(|s| *s).await;
    }
}

/// A new stop channel, not stopped yet.
pub fn stop_channel() -> (StopSender, StopSignal) {
    let (tx, rx) = watch::channel(false);
    (StopSender(tx), StopSignal(rx))
}

/// Runs the server `serve` builds until `stop` completes or the process gets Ctrl-C or SIGTERM:
/// then the [`StopSignal`] it was given fires (it begins its graceful stop on it) and it has
/// `grace` to finish its open calls. Returns the server's result, or `Ok` with a warning when
/// the grace ran out first (the server future is dropped).
pub async fn stop_and_wait<S, B, F>(stop: S, grace: Duration, serve: B) -> anyhow::Result<()>
where
    S: Future<Output = ()> + Send + 'static,
    B: FnOnce(StopSignal) -> F,
    F: Future<Output = anyhow::Result<()>>,
{
    let (tx, signalled) = stop_channel();
    let deadline = signalled.clone();
    tokio::spawn(async move {
        tokio::select! {
            _ = stop => {}
            _ = signal() => {}
        }
        tx.stop();
    });
    tokio::select! {
        served = serve(signalled) => served,
        _ = async move {
            deadline.wait().await;
            tokio::time::sleep(grace).await;
        } => {
            tracing::warn!("open calls did not finish within {grace:?}; exiting");
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn a_server_that_stops_returns_its_result_and_one_that_does_not_is_cut_off() {
        let served = stop_and_wait(async {}, Duration::from_secs(5), |stop| async move {
            stop.wait().await;
            anyhow::bail!("stopped cleanly, with this result")
        })
        .await;
        assert!(served.unwrap_err().to_string().contains("this result"));
        let t = std::time::Instant::now();
        let cut = stop_and_wait(async {}, Duration::from_millis(50), |_| async {
            std::future::pending::<()>().await;
            Ok(())
        })
        .await;
        assert!(cut.is_ok() && t.elapsed() < Duration::from_secs(5));
    }
}
