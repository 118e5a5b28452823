//! Following a run: the stored backlog of its metric events, then live events and status changes
//! from the manager's broadcast channel (WatchRun over gRPC, Server-Sent Events over HTTP), and
//! waiting for a run to settle (StopRun).
//!
//! Run threads publish every stored metric event and every status change on the channel as a
//! [`Notice`]. A watcher subscribes to it *before* reading the stored backlog and skips what it
//! already sent (by sequence number), so no event is lost between the two; a watcher that falls
//! behind the channel reads the store again. Watchers end when the run ends (after its final
//! status) or when the server shuts down.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::{broadcast, mpsc};

use super::error::ApiError;
use super::manager::Manager;
use super::store::StoredEvent;
use super::views::Notice;
use super::views::RunView;

/// Events read from the store per query (while a watcher catches up, or a run rewrites its
/// files from the store).
pub(super) const BACKLOG_PAGE: usize = 2000;
/// Items buffered for one watcher that does not read them yet.
const WATCH_BUFFER: usize = 256;

/// What a watcher receives.
#[derive(Clone, Debug)]
pub enum WatchItem {
    Event(StoredEvent),
    Run(Box<RunView>),
}

impl Manager {
    /// Waits until the run is finished, failed or stopped, or `timeout` passes; returns it then.
    pub async fn wait_settled(&self, id: &str, timeout: Duration) -> Result<RunView, ApiError> {
        let mut bus = self.bus.subscribe();
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            let view = self.get(id)?;
            if view.row.status.is_terminal() {
                return Ok(view);
            }
            loop {
                match tokio::time::timeout_at(deadline, bus.recv()).await {
                    Err(_) => return self.get(id),
                    Ok(Ok(Notice::Run(v))) if v.row.id == id => break,
                    Ok(Err(broadcast::error::RecvError::Closed)) => return self.get(id),
                    Ok(Err(broadcast::error::RecvError::Lagged(_))) => break,
                    Ok(Ok(_)) => {}
                }
            }
        }
    }

    /// Streams the run's events after `after` and its status changes (see WatchRun in
    /// learner.proto). Must be called inside the tokio runtime.
    pub fn watch(
        &self,
        id: &str,
        after: u64,
        keys: Vec<String>,
        follow: bool,
    ) -> Result<mpsc::Receiver<WatchItem>, ApiError> {
        let first = self.get(id)?;
        let me = self
            .me
            .upgrade()
            .ok_or_else(|| ApiError::Unavailable("the server is shutting down".into()))?;
        // Subscribe before the backlog is read: events stored meanwhile arrive on the channel.
        let bus = self.bus.subscribe();
        let (tx, rx) = mpsc::channel(WATCH_BUFFER);
        tokio::spawn(async move {
            me.counters.watchers.fetch_add(1, Ordering::Relaxed);
            me.clone()
                .watch_task(first, after, keys, follow, bus, tx)
                .await;
            me.counters.watchers.fetch_sub(1, Ordering::Relaxed);
        });
        Ok(rx)
    }

    /// Sends the stored events after `*last` (in pages); false when the watcher went away.
    async fn send_backlog(
        self: &Arc<Self>,
        id: &str,
        last: &mut u64,
        keys: &[String],
        tx: &mpsc::Sender<WatchItem>,
    ) -> bool {
        loop {
            let (me, run, after, k) = (self.clone(), id.to_string(), *last, keys.to_vec());
            let page =
                tokio::task::spawn_blocking(move || me.store.events(&run, after, &k, BACKLOG_PAGE))
                    .await;
            let page = match page {
                Ok(Ok(page)) => page,
                Ok(Err(e)) => {
                    tracing::error!(run = id, "reading events for a watcher failed: {e:#}");
                    return false;
                }
                Err(e) => {
                    tracing::error!(run = id, "reading events for a watcher failed: {e}");
                    return false;
                }
            };
            let full = page.len() == BACKLOG_PAGE;
            for e in page {
                *last = e.seq;
                if tx.send(WatchItem::Event(e)).await.is_err() {
                    return false;
                }
            }
            if !full {
                return true;
            }
        }
    }

    async fn watch_task(
        self: Arc<Self>,
        first: RunView,
        after: u64,
        keys: Vec<String>,
        follow: bool,
        mut bus: broadcast::Receiver<Notice>,
        tx: mpsc::Sender<WatchItem>,
    ) {
        let id = first.row.id.clone();
        let mut last = after;
        let terminal = first.row.status.is_terminal();
        if tx.send(WatchItem::Run(Box::new(first))).await.is_err() {
            return;
        }
        if !self.send_backlog(&id, &mut last, &keys, &tx).await || !follow {
            return;
        }
        if terminal {
            if let Ok(v) = self.get(&id) {
                let _ = tx.send(WatchItem::Run(Box::new(v))).await;
            }
            return;
        }
        let mut shutdown = self.shutdown.subscribe();
        loop {
            let notice = tokio::select! {
                n = bus.recv() => n,
                _ = shutdown.wait_for(|s| *s) => return,
                _ = tx.closed() => return,
            };
            match notice {
                Ok(Notice::Event(run, e)) if *run == *id => {
                    if e.seq <= last {
                        continue;
                    }
                    last = e.seq;
                    let wanted = keys.is_empty() || keys.contains(&e.key);
                    if wanted && tx.send(WatchItem::Event(e)).await.is_err() {
                        return;
                    }
                }
                Ok(Notice::Run(v)) if v.row.id == id => {
                    let end = v.row.status.is_terminal();
                    if end && !self.send_backlog(&id, &mut last, &keys, &tx).await {
                        return;
                    }
                    if tx.send(WatchItem::Run(v)).await.is_err() || end {
                        return;
                    }
                }
                Ok(_) => {}
                Err(broadcast::error::RecvError::Lagged(n)) => {
                    tracing::debug!(run = %id, skipped = n, "watcher lagged; reading the store");
                    if !self.send_backlog(&id, &mut last, &keys, &tx).await {
                        return;
                    }
                }
                Err(broadcast::error::RecvError::Closed) => return,
            }
        }
    }
}
