//! `learner serve` and the options it shares with `learner train`.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use vsn_common::ScenarioConfig;
use vsn_common::training::{Credit, OptimizerKind, RunConfig, TrainingConfig};
use vsn_proto::v1::Codec;

use crate::server::{self, PushLimits, ServeOptions};

/// The codec for gradients and weights.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum CodecArg {
    /// Little-endian f32.
    F32,
    /// bfloat16, half the bytes.
    Bf16,
}

impl From<CodecArg> for Codec {
    fn from(value: CodecArg) -> Self {
        match value {
            CodecArg::F32 => Codec::F32Le,
            CodecArg::Bf16 => Codec::Bf16Le,
        }
    }
}

/// The optimizer, on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum OptimizerArg {
    /// A3C's RMSProp with shared statistics.
    Rmsprop,
    /// Adam.
    Adam,
}

/// Command-line overrides of the run config's A3C settings.
#[derive(Debug, Clone, Default, Args)]
pub struct TrainingOverrides {
    /// Learning rate.
    #[arg(long)]
    pub lr: Option<f64>,
    /// Learning rate at the end of annealing.
    #[arg(long)]
    pub lr_final: Option<f64>,
    /// Updates over which the learning rate anneals linearly to --lr-final.
    #[arg(long)]
    pub lr_anneal_updates: Option<u64>,
    /// Entropy regularisation β.
    #[arg(long)]
    pub entropy_beta: Option<f64>,
    /// Discount γ.
    #[arg(long)]
    pub gamma: Option<f64>,
    /// Agent steps per rollout.
    #[arg(long)]
    pub t_max: Option<u32>,
    /// Value loss weight c_v.
    #[arg(long)]
    pub value_coef: Option<f64>,
    /// Global-norm gradient clip (0 for none).
    #[arg(long)]
    pub max_grad_norm: Option<f64>,
    /// The optimizer.
    #[arg(long, value_enum)]
    pub optimizer: Option<OptimizerArg>,
    /// Environments per actor.
    #[arg(long)]
    pub envs_per_actor: Option<u32>,
    /// Train on every sensor's transitions (beyond the paper's one main agent per environment).
    #[arg(long)]
    pub train_all_sensors: Option<bool>,
    /// Reward credit: team (the paper's) or sensor (each sensor its own captures).
    #[arg(long, value_enum)]
    pub credit: Option<CreditArg>,
}

/// The reward credit, on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum CreditArg {
    /// All captures to every trained sensor.
    Team,
    /// Each sensor its own captures.
    Sensor,
}

impl TrainingOverrides {
    /// Applies the given overrides to `config`.
    pub fn apply(&self, config: &mut RunConfig) {
        let t = &mut config.training;
        macro_rules! set {
            ($($field:ident),*) => { $(if let Some(v) = self.$field { t.$field = v; })* };
        }
        set!(lr, lr_final, lr_anneal_updates, entropy_beta, gamma, t_max, value_coef, max_grad_norm);
        set!(envs_per_actor, train_all_sensors);
        if let Some(credit) = self.credit {
            t.credit = match credit {
                CreditArg::Team => Credit::Team,
                CreditArg::Sensor => Credit::Sensor,
            };
        }
        if let Some(optimizer) = self.optimizer {
            t.optimizer = match optimizer {
                OptimizerArg::Rmsprop => OptimizerKind::Rmsprop,
                OptimizerArg::Adam => OptimizerKind::Adam,
            };
        }
        if self.lr.is_some() && self.lr_final.is_none() {
            // A new starting rate keeps the default schedule's shape: the same final fraction of it.
            let defaults = TrainingConfig::default();
            t.lr_final = if t.lr_anneal_updates == 0 { t.lr } else { t.lr * defaults.lr_final / defaults.lr };
        }
    }
}

/// The learner options `serve` and `train` share: the run config, staleness, checkpoints, codec, seed.
#[derive(Debug, Clone, Args)]
pub struct LearnerArgs {
    /// Run config (TOML with [scenario] and [training]); otherwise the run dir's config.toml, else the defaults.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Scenario config (TOML) replacing the run config's scenario.
    #[arg(long)]
    pub scenario: Option<PathBuf>,
    /// Gradients older than this many versions are dropped.
    #[arg(long, default_value_t = 16)]
    pub max_staleness: u64,
    /// Updates between checkpoints.
    #[arg(long, default_value_t = 500)]
    pub checkpoint_every: u64,
    /// Checkpoints kept in the run dir.
    #[arg(long, default_value_t = 3)]
    pub keep_checkpoints: usize,
    /// Codec of gradients and weights (actors must match).
    #[arg(long, value_enum, default_value = "f32")]
    pub codec: CodecArg,
    /// Start from fresh weights even when the run dir holds checkpoints.
    #[arg(long)]
    pub fresh: bool,
    /// Seed of the initial weights (and, in `train`, of the actors).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Pushes per second one actor id may make (0: no limit); more are refused with RESOURCE_EXHAUSTED.
    #[arg(long, default_value_t = PushLimits::default().max_push_rate)]
    pub max_push_rate: f64,
    /// Gradients with a global norm above this, before clipping, are refused with OUT_OF_RANGE (0: no limit).
    #[arg(long, default_value_t = PushLimits::default().max_gradient_norm)]
    pub max_gradient_norm: f64,
    /// Serve Prometheus metrics over HTTP on this address (e.g. 127.0.0.1:9100; port 0 picks one).
    #[arg(long)]
    pub metrics: Option<String>,
    /// A3C settings.
    #[command(flatten)]
    pub training: TrainingOverrides,
}

impl LearnerArgs {
    /// The run config from `--config`, else the run dir's `config.toml`, else the defaults; then `--scenario`
    /// and the overrides.
    pub fn run_config(&self, run_dir: &Path) -> Result<RunConfig> {
        let recorded = run_dir.join("config.toml");
        let mut run_config = match &self.config {
            Some(path) => RunConfig::from_file(path)?,
            None if recorded.is_file() => RunConfig::from_file(&recorded)?,
            None => RunConfig::default(),
        };
        if let Some(path) = &self.scenario {
            run_config.scenario = ScenarioConfig::from_file(path)?;
        }
        self.training.apply(&mut run_config);
        run_config.validate("the command line")?;
        Ok(run_config)
    }

    /// The serve options for `run_dir` with `config`.
    pub fn serve_options(&self, run_dir: &Path, config: RunConfig, token: Option<String>) -> ServeOptions {
        ServeOptions {
            tls: None,
            limits: PushLimits { max_push_rate: self.max_push_rate, max_gradient_norm: self.max_gradient_norm },
            token,
            run_dir: run_dir.to_owned(),
            config,
            max_staleness: self.max_staleness,
            checkpoint_every: self.checkpoint_every,
            keep_checkpoints: self.keep_checkpoints,
            codec: self.codec.into(),
            fresh: self.fresh,
            seed: self.seed,
        }
    }
}

/// Options of `learner serve`.
#[derive(Debug, Args)]
pub struct ServeArgs {
    /// Address to listen on; 127.0.0.1 unless asked otherwise.
    #[arg(long, default_value = "127.0.0.1:50051")]
    pub listen: String,
    /// Run dir for the config, checkpoints and metrics.
    #[arg(long)]
    pub run_dir: PathBuf,
    /// File holding a shared secret; every Learner RPC must then carry it as `authorization: Bearer TOKEN`.
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// PEM certificate (chain) of the learner: serve TLS (actors then connect to https://…).
    #[arg(long, requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// PEM CA certificate: require client certificates it signed (mutual TLS).
    #[arg(long, requires = "tls_cert")]
    pub tls_client_ca: Option<PathBuf>,
    /// The learner.
    #[command(flatten)]
    pub learner: LearnerArgs,
}

/// A future that completes on SIGINT or SIGTERM. The handlers are installed when this is called, not when the
/// future is first polled, so that a signal that comes right after startup is not the default one that kills.
/// Must be called inside a tokio runtime.
pub fn shutdown_signal() -> impl std::future::Future<Output = ()> {
    use tokio::signal::unix::{SignalKind, signal};
    let mut term = signal(SignalKind::terminate()).expect("SIGTERM handler");
    let mut int = signal(SignalKind::interrupt()).expect("SIGINT handler");
    async move {
        tokio::select! {
            _ = term.recv() => tracing::info!("SIGTERM: shutting down"),
            _ = int.recv() => tracing::info!("SIGINT: shutting down"),
        }
    }
}

/// Starts the Prometheus endpoint on `address`, if given, and prints `metrics on ADDR` (for port 0).
pub async fn start_metrics(address: Option<&str>) -> Result<()> {
    if let Some(address) = address {
        let bound = vsn_common::telemetry::start_metrics_endpoint(address).await?;
        println!("metrics on {bound}");
    }
    Ok(())
}

/// Runs `learner serve`.
pub fn run(args: &ServeArgs) -> Result<()> {
    let config = args.learner.run_config(&args.run_dir)?;
    let token = args.token_file.as_deref().map(vsn_proto::transport::read_token).transpose()?;
    let mut options = args.learner.serve_options(&args.run_dir, config, token);
    if let (Some(cert), Some(key)) = (&args.tls_cert, &args.tls_key) {
        options.tls = Some(vsn_proto::transport::server_tls(cert, key, args.tls_client_ca.as_deref())?);
    }
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    runtime.block_on(async {
        let listener = tokio::net::TcpListener::bind(&args.listen)
            .await
            .with_context(|| format!("cannot listen on {}", args.listen))?;
        let address = listener.local_addr()?;
        start_metrics(args.learner.metrics.as_deref()).await?;
        let prepared = server::prepare(options)?;
        let shutdown = shutdown_signal();
        // One line on stdout, so that a parent process can learn the port when listening on port 0.
        println!("listening on {address}");
        tracing::info!(%address, "learner serving");
        let last = prepared.serve(listener, shutdown).await?;
        tracing::info!(version = last.version, "learner stopped");
        Ok(())
    })
}
