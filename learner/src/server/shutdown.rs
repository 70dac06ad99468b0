//! The learner's shutdown flag, as the tasks that end with it wait for it.

use tokio::sync::watch;

/// Completes once the shutdown flag is set (or its sender is gone).
pub(super) async fn stopped(shutdown: &mut watch::Receiver<bool>) {
    let _ = shutdown.wait_for(|&stop| stop).await;
}
