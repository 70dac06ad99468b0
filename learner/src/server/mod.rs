//! `learner serve`: the gRPC `vsn.v1.Learner` service over the global parameters.
//!
//! Pushes are validated in the request handlers, so a bad message is refused before it reaches the
//! parameters. Accepted gradients go, in order of arrival, to one apply thread that owns the parameters and the
//! optimizer and publishes each new version on a `tokio::sync::watch` channel, which gives every subscriber the
//! latest weights without queueing stale ones.
//!
//! - [`validate`]: the checks of one push, from a `GradientPush` to an accepted gradient or a refusal.
//! - [`rate`]: the push and weight rate limits, per actor and per client, and the weight streams a client may
//!   hold.
//! - [`share`]: each client's share of the gradients used, so that no client can churn the version.
//! - [`aggregate`]: how gradients become updates (batch size from the actors, staleness weights, fairness).
//! - `apply`: the apply thread (duplicates, batches, clip, optimizer, version, checkpoints).
//! - [`dedup`]: the outcomes of recent pushes by identity, so that a push sent again is applied at most once.
//! - [`order`]: the reproducible mode's slots and round-robin order of pushes.
//! - `weights`: weight snapshots, encoded once per version, and their delivery to subscribers.
//! - `writer`: the checkpoint writer thread, so that a slow disk never holds an update.
//! - [`counters`]: the counters and the Prometheus export, as typed values; `metrics_task` writes them to
//!   `metrics.jsonl` (the record is `vsn_artifacts::metrics`'); [`noise`]: the gradient noise scale.
//! - `options`: [`ServeOptions`], [`PushLimits`], [`Reproducible`]; `run_files`: the run dir's config changes,
//!   CPU record, and the metrics and events of an earlier run set aside; `watchdog`: NOT_SERVING on a stall.
//! - [`board`]: the TensorBoard event file of a learner start (the records as scalars, the config as text).
//! - [`live_eval`]: evaluations and episode images of the current weights during training, at low priority.
//! - `auth`: the token check and the layer that counts refusals tonic makes itself.
//! - `service`: the RPC handlers.
//!
//! This file holds the set-up and the listener: [`prepare`] the state, then [`Prepared::serve`] on a listener
//! until a shutdown future completes, or both at once with [`run`].

pub mod aggregate;
mod apply;
mod auth;
pub mod board;
pub mod counters;
pub mod dedup;
pub mod live_eval;
mod metrics_task;
pub mod noise;
pub mod order;
pub mod rate;
mod service;
pub mod share;
pub mod validate;

mod options;
mod run_files;
mod watchdog;
mod weights;
mod writer;

pub use options::*;
pub use run_files::{CPU_FILE, cpu_model};
use run_files::{open_board, record_config_change, record_cpu, set_aside_metrics};
use watchdog::watchdog;

use std::future::Future;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use anyhow::{Context, Result};
use tokio::net::TcpListener;
use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::TcpListenerStream;
use tonic::service::interceptor::InterceptedService;
use tonic_health::ServingStatus;
use vsn_common::config::RunConfig;
use vsn_proto::MAX_MESSAGE_BYTES;
use vsn_proto::convert::fingerprint;
use vsn_proto::v1::Codec;
use vsn_proto::v1::learner_server::LearnerServer;

pub use aggregate::AggregationRule;
pub use apply::ApplyError;
pub use board::TENSORBOARD_DIR;
pub use counters::{CaptureMark, Counters, EvalPoint, MetricsRecord, Vitals};
pub use live_eval::LiveEval;
use vsn_artifacts::checkpoint::{self, Checkpoint};
use vsn_artifacts::run_dir;

use apply::{ApplyMessage, ApplySettings, apply_loop};
use auth::{TokenCheck, codec_refusal};
use service::{ConfigToml, Service};
use weights::WeightSnapshot;

/// The run dir's metrics file: one [`MetricsRecord`] a line.
pub const METRICS_FILE: &str = "metrics.jsonl";

/// The gRPC name of the learner service, as the health service reports it.
pub const LEARNER_SERVICE: &str = "vsn.v1.Learner";

/// How long connections may stay open after shutdown before they are cut.
const SHUTDOWN_GRACE: Duration = Duration::from_secs(3);

/// How long a learner whose apply thread stopped goes on answering pushes (with the reason) before it stops.
const APPLY_FAILURE_NOTICE: Duration = Duration::from_secs(2);

/// Accepted gradients that may wait for the apply thread; a full queue holds handlers back.
const APPLY_QUEUE: usize = 64;

/// How often the watchdog looks at the apply thread.
const WATCHDOG_TICK: Duration = Duration::from_millis(250);

/// Completes once the shutdown flag is set (or its sender is gone).
async fn stopped(shutdown: &mut watch::Receiver<bool>) {
    let _ = shutdown.wait_for(|&stop| stop).await;
}

/// A learner that has been set up and is ready to serve.
pub struct Prepared {
    service: Service,
    token: Option<String>,
    tls: Option<tonic::transport::ServerTlsConfig>,
    apply_thread: std::thread::JoinHandle<Result<Checkpoint, ApplyError>>,
    apply_stall_limit: Duration,
    apply_stop: mpsc::Sender<ApplyMessage>,
    shutdown_tx: watch::Sender<bool>,
    metrics_path: PathBuf,
    board: Option<board::Board>,
    evals: Option<std::sync::mpsc::Receiver<board::EvalReport>>,
    /// Dropped when serving ends, which stops the live evaluation thread.
    live_stop: Option<std::sync::mpsc::Sender<()>>,
    /// The counters, for progress displays.
    pub counters: Arc<Counters>,
}

/// Loads or creates the global state, writes the run dir's config, and starts the apply thread.
pub fn prepare(options: ServeOptions) -> Result<Prepared> {
    std::fs::create_dir_all(&options.run_dir)
        .with_context(|| format!("cannot create run dir {}", options.run_dir.display()))?;
    let config_path = options.run_dir.join("config.toml");
    let config_text = options.config.to_toml_string();
    record_config_change(&options.run_dir, &config_text)?;
    // Atomic, like checkpoints: a crash mid-write must not leave a config that blocks the next start.
    run_dir::write_atomic(&config_path, config_text.as_bytes())
        .with_context(|| format!("cannot write {}", config_path.display()))?;
    record_cpu(&options.run_dir, options.fresh, options.reproducible.is_some())?;
    let checkpoint_dir = options.run_dir.join("checkpoints");
    let initial = checkpoint::resume(&checkpoint_dir, options.fresh, options.seed, options.config.training.optimizer)?;
    let counters = Arc::new(Counters::default());
    counters.version.store(initial.version, Ordering::Relaxed);
    let metrics_path = options.run_dir.join(METRICS_FILE);
    if options.fresh {
        set_aside_metrics(&options.run_dir)?;
    } else {
        counters
            .agent_steps_before
            .store(vsn_artifacts::metrics::recorded_agent_steps(&metrics_path), Ordering::Relaxed);
    }
    let board = options.tensorboard.then(|| open_board(&options, initial.version, &config_text)).flatten();
    // Unique to this start, so that weights, and gradients computed from them, name the start they come from.
    let lineage = bytes::Bytes::from(vsn_common::unique_bytes());
    let initial_snapshot = WeightSnapshot::new(initial.version, initial.updates, &initial.params, lineage.clone());
    let (publish, weights) = watch::channel(Arc::new(initial_snapshot));
    let (live_stop, evals) = if options.live_eval.is_on() {
        let (reports, evals) = std::sync::mpsc::channel();
        let (stop, stopped) = std::sync::mpsc::channel();
        let scenario = options.config.scenario.clone();
        live_eval::spawn(options.live_eval, scenario, weights.clone(), reports, stopped)
            .context("cannot start the live evaluation thread")?;
        (Some(stop), Some(evals))
    } else {
        (None, None)
    };
    let (apply_tx, apply_rx) = mpsc::channel(APPLY_QUEUE);
    let (shutdown_tx, shutdown) = watch::channel(false);
    let config_toml = ConfigToml {
        scenario: options.config.scenario.to_toml_string(),
        training: toml::to_string(&options.config.training).expect("training serialises"),
    };
    let reporting = writer::Reporting {
        counters: counters.clone(),
        max_failures: options.max_checkpoint_failures,
        apply: apply_tx.clone(),
    };
    let writer = writer::CheckpointWriter::spawn(checkpoint_dir, options.keep_checkpoints, reporting)
        .context("cannot start the checkpoint writer thread")?;
    let streams = Arc::new(rate::StreamSlots::default());
    let settings = ApplySettings {
        training: options.config.training.clone(),
        aggregation: options.aggregation,
        writer,
        checkpoint_every: options.checkpoint_every,
        lineage: lineage.clone(),
        reproducible: options.reproducible,
        streams: streams.clone(),
        stall_limit: options.apply_stall_limit,
    };
    let thread_counters = counters.clone();
    // The clock a batch's quorum wait needs, on the apply thread itself.
    let timer = tokio::runtime::Builder::new_current_thread()
        .enable_time()
        .build()
        .context("cannot make the apply thread's timer")?;
    let apply_failed = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let thread_failed = apply_failed.clone();
    let apply_thread = std::thread::Builder::new()
        .name("apply".into())
        .spawn(move || {
            // The queue outlives the loop, so that a push refused because the loop ended sees the flag set.
            let mut queue = apply_rx;
            let ended = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                apply_loop(initial, settings, &mut queue, publish, thread_counters, &timer)
            }));
            match ended {
                Ok(Ok(state)) => Ok(state),
                Ok(Err(error)) => {
                    thread_failed.store(true, Ordering::SeqCst);
                    // Said at once: the server notices the thread is gone and stops, but the reason is here.
                    tracing::error!(%error, "the apply thread failed; the learner can no longer apply updates");
                    Err(error)
                }
                Err(panic) => {
                    thread_failed.store(true, Ordering::SeqCst);
                    std::panic::resume_unwind(panic)
                }
            }
        })
        .context("cannot start the apply thread")?;
    let service = Service {
        fingerprint: fingerprint(options.codec),
        limits: options.limits,
        bounds: validate::StatsBounds::for_run(&options.config),
        lineage,
        rate: Default::default(),
        host_rate: Default::default(),
        weights_rate: Default::default(),
        streams,
        slots: options.reproducible.map(|run| order::SlotTable::new(run.slots, options.seed)),
        config_toml,
        counters: counters.clone(),
        apply: apply_tx.clone(),
        apply_failed,
        weights,
        shutdown,
    };
    Ok(Prepared {
        service,
        token: options.token,
        tls: options.tls,
        apply_thread,
        apply_stall_limit: options.apply_stall_limit,
        apply_stop: apply_tx,
        shutdown_tx,
        metrics_path,
        board,
        evals,
        live_stop,
        counters,
    })
}

impl Prepared {
    /// Serves on `listener` until `shutdown` completes; then ends the weight streams, drains the apply queue and
    /// writes the final checkpoint, which it returns.
    pub async fn serve(self, listener: TcpListener, shutdown: impl Future<Output = ()> + Send) -> Result<Checkpoint> {
        let Prepared {
            service,
            token,
            tls,
            apply_thread,
            apply_stall_limit,
            apply_stop,
            shutdown_tx,
            metrics_path,
            board,
            evals,
            live_stop,
            counters,
        } = self;
        // The metrics writer has its own stop, given once the apply thread has applied what was gathered, so that
        // the last line counts every push.
        let (metrics_stop, metrics_stopped) = watch::channel(false);
        let metrics = metrics_task::write_metrics(metrics_path, counters.clone(), board, evals, metrics_stopped);
        let metrics = tokio::spawn(metrics);
        let server = LearnerServer::new(service)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES);
        let server = InterceptedService::new(server, TokenCheck::new(token.as_deref(), counters.clone()));
        let (health, health_service) = tonic_health::server::health_reporter();
        health.set_service_status(LEARNER_SERVICE, ServingStatus::Serving).await;
        // Health for Prometheus (the shipped alert rules): 1 while SERVING, 0 once NOT_SERVING.
        metrics::gauge!("vsn_learner_serving").set(1.0);
        let watchdog = tokio::spawn(watchdog(counters.clone(), health.clone(), apply_stall_limit));
        let stop_streams = shutdown_tx.clone();
        let mut fired = shutdown_tx.subscribe();
        let apply_gone = apply_stop.clone();
        let signal = async move {
            // The apply thread drops its queue's receiver when it ends; before a shutdown only a failure or a
            // panic ends it. Liveness then says so, and the learner stops so that an orchestrator restarts it.
            let apply_died = tokio::select! {
                () = shutdown => false,
                () = apply_gone.closed() => true,
            };
            if apply_died {
                tracing::error!("the apply thread stopped: health is NOT_SERVING and the learner exits");
            }
            // Ended before the last word on health, which stays NOT_SERVING.
            watchdog.abort();
            let _ = watchdog.await;
            metrics::gauge!("vsn_learner_serving").set(0.0);
            health.set_service_status("", ServingStatus::NotServing).await;
            health.set_service_status(LEARNER_SERVICE, ServingStatus::NotServing).await;
            if apply_died {
                // A moment in which pushes still reach the handlers and are told why they fail.
                tokio::time::sleep(APPLY_FAILURE_NOTICE).await;
            }
            // Weight streams would keep the server from returning: end them first.
            let _ = stop_streams.send(true);
        };
        let mut builder = vsn_proto::transport::server();
        if let Some(tls) = tls {
            builder = builder.tls_config(tls).context("invalid TLS certificate or key")?;
        }
        let serving = builder
            .layer(tower::util::MapResponseLayer::new(move |response: http::Response<tonic::body::Body>| {
                if let Some(reason) = codec_refusal(&response) {
                    counters.reject(reason);
                }
                response
            }))
            .add_service(health_service)
            .add_service(server)
            .serve_with_incoming_shutdown(TcpListenerStream::new(listener), signal);
        // Graceful shutdown waits for clients to close their connections; one that never does must not keep the
        // learner (and its final checkpoint) from stopping.
        tokio::select! {
            served = serving => served.context("the gRPC server failed")?,
            _ = async { stopped(&mut fired).await; tokio::time::sleep(SHUTDOWN_GRACE).await } => {
                tracing::warn!("clients still connected {} s after shutdown; closing them", SHUTDOWN_GRACE.as_secs());
            }
        }
        let _ = shutdown_tx.send(true);
        drop(live_stop);
        let _ = apply_stop.send(ApplyMessage::Stop).await;
        let joined = tokio::task::spawn_blocking(move || apply_thread.join()).await.context("apply thread join");
        let _ = metrics_stop.send(true);
        let _ = metrics.await;
        let state = joined?.map_err(|_| anyhow::anyhow!("the apply thread panicked"))?;
        Ok(state?)
    }
}

/// Runs a learner on `listener` until `shutdown`; the entry point of `learner serve` and of tests.
pub async fn run(
    listener: TcpListener,
    options: ServeOptions,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<Checkpoint> {
    prepare(options)?.serve(listener, shutdown).await
}

#[cfg(test)]
mod tests;
