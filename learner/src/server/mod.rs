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
//! - [`pushers`]: the actors whose pushes keep arriving, which the batch size and the shares follow.
//! - [`share`]: each client's share of the gradients used, so that no client can churn the version.
//! - [`aggregate`]: how gradients become updates (batch size from the pushing actors, the quorum deadline,
//!   staleness weights, fairness).
//! - `apply`: the apply thread (duplicates, batches, clip, optimizer, version, checkpoints).
//! - [`emulate`]: a cluster of N machines in virtual time, on the apply thread's own code.
//! - [`dedup`]: the outcomes of recent pushes by identity, so that a push sent again is applied at most once.
//! - [`registrations`]: which actors and sessions registered through which client: what a relay may speak for.
//! - [`order`]: the reproducible mode's slots and round-robin order of pushes.
//! - `weights`: weight snapshots, encoded once per version, and their delivery to subscribers.
//! - `writer`: the checkpoint writer thread, so that a slow disk never holds an update.
//! - [`counters`]: the counters and the Prometheus export, as typed values; `metrics_task` writes them to
//!   `metrics.jsonl` (the record is `vsn_artifacts::metrics`'); [`noise`]: the gradient noise scale.
//! - `options`: [`ServeOptions`], [`PushLimits`], [`Reproducible`]; `run_files`: the run dir's config changes,
//!   CPU record, and the metrics and events of an earlier run set aside; `watchdog`: NOT_SERVING on a stall.
//! - [`board`]: the TensorBoard event file of a learner start (the records as scalars, the config as text).
//! - [`live_eval`]: evaluations and episode images of the current weights during training, at low priority.
//! - `auth`: the token check (and the role it gives: actor or relay) and the layer that counts refusals tonic makes
//!   itself.
//! - `service`: the RPC handlers.
//!
//! Architecture invariant: every arrow in `server/` points down. This file holds only the set-up and the listener
//! and re-exports what the crate uses; no child module imports from it (each shared item lives in the file that
//! owns it: the shutdown flag in `shutdown`, the metrics file's name in `run_files`, the service's name in
//! `service`), and the checkpoint writer reports to the apply thread through a type of its own.
//!
//! This file holds the set-up and the listener: [`prepare`] the state, then [`Learner::serve`] on a listener
//! until a shutdown future completes, or both at once with [`run`].

pub mod aggregate;
mod apply;
pub(crate) mod auth;
pub mod board;
pub mod counters;
pub mod dedup;
pub mod emulate;
pub mod live_eval;
mod metrics_task;
pub mod noise;
pub mod order;
pub mod pushers;
pub mod rate;
pub mod registrations;
pub(crate) mod service;
pub mod share;
pub mod sums;
pub mod validate;

mod options;
mod run_files;
mod shutdown;
mod watchdog;
mod weights;
mod writer;

pub use options::*;
pub use run_files::{CPU_FILE, METRICS_FILE, cpu_model};
use run_files::{open_events, record_config_change, record_cpu, set_aside_metrics};
pub use service::LEARNER_SERVICE;
use shutdown::stopped;
use watchdog::watchdog;

use std::future::Future;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use anyhow::{Context, Result};
use tokio::net::TcpListener;
use tokio::sync::{mpsc, watch};
use tonic::service::interceptor::InterceptedService;
use tonic_health::ServingStatus;
use vsn_proto::MAX_MESSAGE_BYTES;
use vsn_proto::convert::fingerprint;
use vsn_proto::v1::learner_server::LearnerServer;

pub use aggregate::AggregationRule;
pub use apply::ApplyError;
pub use board::TENSORBOARD_DIR;
pub use counters::{CaptureMark, Counters, EvalPoint, MetricsRecord, Vitals};
pub use live_eval::LiveEval;
use vsn_artifacts::checkpoint::{self, Checkpoint};
use vsn_artifacts::run_dir;
use vsn_common::a3c::PolicyPrior;

use apply::{ApplySettings, ApplyThread};
use auth::{TokenCheck, codec_refusal};
use service::{ConfigToml, Service};
use weights::WeightSnapshot;

/// How long connections may stay open after shutdown before they are cut.
const SHUTDOWN_GRACE: Duration = Duration::from_secs(3);

/// How long a learner whose apply thread stopped goes on answering pushes (with the reason) before it stops.
const APPLY_FAILURE_NOTICE: Duration = Duration::from_secs(2);

/// Accepted gradients that may wait for the apply thread; a full queue holds handlers back.
const APPLY_QUEUE: usize = 64;

/// A learner set up and ready to serve: its gRPC service, the apply thread that owns the parameters, and what
/// reports on it. [`Learner::serve`] runs it to its final checkpoint.
pub struct Learner {
    service: Service,
    token: Option<String>,
    relay_token: Option<String>,
    tls: Option<tonic::transport::ServerTlsConfig>,
    apply: ApplyThread,
    /// How long pushes may wait with nothing applied before health says NOT_SERVING.
    apply_stall_limit: Duration,
    shutdown_tx: watch::Sender<bool>,
    reports: metrics_task::Reports,
    /// Dropped when serving ends, which stops the live evaluation thread.
    live_stop: Option<std::sync::mpsc::Sender<()>>,
    /// The counters, for progress displays.
    pub counters: Arc<Counters>,
}

/// Loads or creates the global state, writes the run dir's config, and starts the apply thread.
pub fn prepare(options: ServeOptions) -> Result<Learner> {
    if options.relay_token.is_some() && options.relay_token == options.token {
        anyhow::bail!(
            "the relay token is the actors' token: a relay's credential must be its own, or every actor could send sums \
             (make one with `learner token --out relay-token`)"
        );
    }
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
    let board = options.tensorboard.then(|| open_events(&options, initial.version, &config_text)).flatten();
    // Unique to this start, so that weights, and gradients computed from them, name the start they come from.
    let lineage = bytes::Bytes::from(vsn_common::unique_bytes());
    let initial_snapshot = WeightSnapshot::new(&initial, lineage.clone());
    let (publish, weights) = watch::channel(Arc::new(initial_snapshot));
    let (live_stop, evals) = if options.live_eval.is_on() {
        let (reports, evals) = std::sync::mpsc::channel();
        let (stop, stopped) = std::sync::mpsc::channel();
        let learned = (options.config.scenario.clone(), PolicyPrior::of(&options.config.training));
        live_eval::spawn(options.live_eval, learned, weights.clone(), reports, stopped)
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
        wake: apply::wake_on_writer_failure(apply_tx.clone()),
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
        stall_limit: options.apply_stall_limit,
    };
    let apply = ApplyThread::spawn(initial, settings, (apply_tx, apply_rx), publish, counters.clone())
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
        apply: apply.queue(),
        apply_failed: apply.failed(),
        weights,
        shutdown,
        registrations: Default::default(),
        said: Default::default(),
    };
    Ok(Learner {
        service,
        token: options.token,
        relay_token: options.relay_token,
        tls: options.tls,
        apply,
        apply_stall_limit: options.apply_stall_limit,
        shutdown_tx,
        reports: metrics_task::Reports { path: metrics_path, board, evals },
        live_stop,
        counters,
    })
}

impl Learner {
    /// Serves on `listener` until `shutdown` completes; then ends the weight streams, drains the apply queue and
    /// writes the final checkpoint, which it returns.
    pub async fn serve(self, listener: TcpListener, shutdown: impl Future<Output = ()> + Send) -> Result<Checkpoint> {
        let Learner {
            service,
            token,
            relay_token,
            tls,
            apply,
            apply_stall_limit,
            shutdown_tx,
            reports,
            live_stop,
            counters,
        } = self;
        // The metrics writer has its own stop, given once the apply thread has applied what was gathered, so that
        // the last line counts every push.
        let (metrics_stop, metrics_stopped) = watch::channel(false);
        let metrics = metrics_task::write_metrics(reports, counters.clone(), metrics_stopped);
        let metrics = tokio::spawn(metrics);
        let server = LearnerServer::new(service)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES);
        let server = InterceptedService::new(
            server,
            TokenCheck::new(token.as_deref(), relay_token.as_deref(), counters.clone()),
        );
        let (health, health_service) = tonic_health::server::health_reporter();
        health.set_service_status(LEARNER_SERVICE, ServingStatus::Serving).await;
        // Health for Prometheus (the shipped alert rules): 1 while SERVING, 0 once NOT_SERVING.
        metrics::gauge!("vsn_learner_serving").set(1.0);
        let watchdog = tokio::spawn(watchdog(counters.clone(), health.clone(), apply_stall_limit));
        let stop_streams = shutdown_tx.clone();
        let mut fired = shutdown_tx.subscribe();
        let apply_gone = apply.queue();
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
            .serve_with_incoming_shutdown(vsn_proto::transport::incoming(listener), signal);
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
        let state = apply.stop().await;
        let _ = metrics_stop.send(true);
        let _ = metrics.await;
        Ok(state??)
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
