//! Logs and Prometheus metrics, the same way in every binary.
//!
//! - [`init_logging`]: tracing to stderr, as text or as JSON lines (`--log-format json`), filtered by `RUST_LOG`.
//! - [`serve_metrics`]: installs the global `metrics` recorder and serves its Prometheus text on `GET` of any path
//!   of a listener the caller bound (port 0 works, so tests and several processes on one host never collide).
//!
//! Histograms are exported with real buckets ([`HISTOGRAM_BUCKETS`]), not as summaries, so that Prometheus can
//! aggregate them across actors.

use std::convert::Infallible;
use std::future::Future;
use std::time::Duration;

use http_body_util::Full;
use hyper::body::Bytes;
use hyper::{Request, Response};
use hyper_util::rt::TokioIo;
use metrics_exporter_prometheus::{BuildError, Matcher, PrometheusBuilder, PrometheusHandle};
use tokio::net::TcpListener;

/// How log lines are written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LogFormat {
    /// Human-readable lines.
    #[default]
    Text,
    /// One JSON object per line.
    Json,
}

/// Installs the tracing subscriber on stderr, with `RUST_LOG` as the filter (`info` when unset).
pub fn init_logging(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    // Colour only on a terminal: log files and container logs get plain text.
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let builder = tracing_subscriber::fmt().with_writer(std::io::stderr).with_env_filter(filter).with_ansi(ansi);
    match format {
        LogFormat::Text => builder.init(),
        LogFormat::Json => builder.json().flatten_event(true).init(),
    }
}

/// Bucket bounds per histogram name suffix: staleness in versions, norms, and durations in seconds.
pub const HISTOGRAM_BUCKETS: &[(&str, &[f64])] = &[
    ("staleness", &[0.0, 1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 24.0, 32.0, 64.0]),
    ("batch_size", &[1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 256.0, 512.0]),
    ("grad_norm", &[0.01, 0.1, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 40.0, 100.0, 1e3, 1e4, 1e5, 1e6]),
    ("seconds", &[0.001, 0.005, 0.01, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0]),
];

/// Errors of setting up the metrics endpoint.
#[derive(Debug, thiserror::Error)]
pub enum TelemetryError {
    /// The Prometheus recorder could not be built or installed (a second install, say).
    #[error("cannot install the Prometheus recorder: {0}")]
    Recorder(#[from] BuildError),
    /// The endpoint's address could not be bound.
    #[error("cannot listen for metrics on {address}: {source}")]
    Bind {
        /// The address asked for.
        address: String,
        /// What the OS said.
        source: std::io::Error,
    },
}

/// Binds `address` and serves the metrics there for the rest of the process; returns the bound address (the
/// port when `address` asked for port 0). Must be called inside a tokio runtime.
pub async fn start_metrics_endpoint(address: &str) -> Result<std::net::SocketAddr, TelemetryError> {
    let bind_error = |source| TelemetryError::Bind { address: address.to_owned(), source };
    let listener = TcpListener::bind(address).await.map_err(bind_error)?;
    let bound = listener.local_addr().map_err(bind_error)?;
    serve_metrics(listener, std::future::pending())?;
    tracing::info!(address = %bound, "Prometheus metrics served");
    Ok(bound)
}

/// Installs the global Prometheus recorder, without an endpoint.
pub fn install_recorder() -> Result<PrometheusHandle, TelemetryError> {
    let mut builder = PrometheusBuilder::new();
    for (suffix, buckets) in HISTOGRAM_BUCKETS {
        builder = builder.set_buckets_for_metric(Matcher::Suffix((*suffix).to_owned()), buckets)?;
    }
    Ok(builder.install_recorder()?)
}

/// Installs the recorder and serves the metrics on `listener` over HTTP/1.1 until `shutdown` completes.
///
/// Must be called inside a tokio runtime; it returns at once and serves on a spawned task.
pub fn serve_metrics(
    listener: TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), TelemetryError> {
    let handle = install_recorder()?;
    let upkeep = handle.clone();
    tokio::spawn(async move {
        // Histograms keep raw samples until upkeep folds them into buckets.
        let mut ticker = tokio::time::interval(Duration::from_secs(5));
        loop {
            ticker.tick().await;
            upkeep.run_upkeep();
        }
    });
    tokio::spawn(async move {
        tokio::pin!(shutdown);
        loop {
            let stream = tokio::select! {
                accepted = listener.accept() => match accepted {
                    Ok((stream, _)) => stream,
                    Err(error) => {
                        tracing::warn!(%error, "metrics endpoint: accept failed");
                        continue;
                    }
                },
                _ = &mut shutdown => break,
            };
            let handle = handle.clone();
            tokio::spawn(async move {
                let service = hyper::service::service_fn(move |_request: Request<hyper::body::Incoming>| {
                    let body = handle.render();
                    async move {
                        let response = Response::builder()
                            .header("content-type", "text/plain; version=0.0.4")
                            .body(Full::new(Bytes::from(body)))
                            .expect("static headers are valid");
                        Ok::<_, Infallible>(response)
                    }
                });
                let connection = hyper::server::conn::http1::Builder::new();
                if let Err(error) = connection.serve_connection(TokioIo::new(stream), service).await {
                    tracing::debug!(%error, "metrics connection ended");
                }
            });
        }
    });
    Ok(())
}
