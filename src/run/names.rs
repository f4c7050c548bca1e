//! The stable metric names of every run, declared once. Logs (progress.csv columns, metrics.jsonl
//! keys, TensorBoard tags) use exactly these strings, so plots and sweep tools keep working across
//! versions; never build a metric name with `format!` in a loop. Namespaces follow CleanRL:
//! `charts/` (returns, scores), `losses/`, `values/` (learned scalars, Q magnitudes), `perf/` (speed).
//! Add a name here when an algorithm needs one; renaming one breaks users' scripts.

/// A metric: its stable name and what it measures (with unit).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Metric {
    /// The name used in every log, e.g. `losses/critic`.
    pub name: &'static str,
    /// What it is, with its unit.
    pub doc: &'static str,
}

const fn m(name: &'static str, doc: &'static str) -> Metric {
    Metric { name, doc }
}

/// Global steps per second of wall time since the previous log row (steps/s); logged by the run itself.
pub const STEPS_PER_SEC: Metric = m("perf/steps_per_sec", "global steps per second since the previous log row");
/// Environment steps per second (steps/s).
pub const ENV_STEPS_PER_SEC: Metric = m("perf/env_steps_per_sec", "environment steps per second");
/// Undiscounted return of the latest finished training episode.
pub const EPISODIC_RETURN: Metric = m("charts/episodic_return", "return of the latest training episode");
/// Length of the latest finished training episode (steps).
pub const EPISODE_LENGTH: Metric = m("charts/episode_length", "length of the latest training episode, steps");
/// Body-mass scale the latest finished training episode ran under (1 = nominal).
pub const EPISODE_MASS_RATIO: Metric =
    m("charts/episode_mass_ratio", "body-mass scale of the latest training episode (1 = nominal)");
/// Joint-damping scale the latest finished training episode ran under (1 = nominal).
pub const EPISODE_DAMPING_RATIO: Metric =
    m("charts/episode_damping_ratio", "joint-damping scale of the latest training episode (1 = nominal)");
/// Mean undiscounted return over the latest evaluation's episodes.
pub const EVAL_RETURN: Metric = m("charts/eval_return", "mean return of the latest evaluation");
/// Mean D4RL-normalised score (×100) over the latest evaluation's episodes; the best-checkpoint key.
pub const NORMALIZED_RETURN: Metric =
    m("charts/normalized_return", "mean D4RL-normalised score ×100 of the latest evaluation");
/// Mean D4RL-normalised score ×100 of an online run's final evaluation (`final_eval.csv`: the
/// training MDPs' grid, `online.final_episodes` episodes), logged once at the last step.
pub const FINAL_NORMALIZED_RETURN: Metric = m(
    "charts/final_normalized_return",
    "mean D4RL-normalised score ×100 of the final evaluation over the training MDPs' grid",
);
/// Critic (Q) loss.
pub const LOSS_CRITIC: Metric = m("losses/critic", "critic TD loss, mean over the batch and both critics");
/// Actor (policy) loss.
pub const LOSS_ACTOR: Metric = m("losses/actor", "actor loss");
/// Entropy-temperature loss.
pub const LOSS_ALPHA: Metric = m("losses/alpha", "entropy temperature loss");
/// COMBO's conservative (CQL) penalty.
pub const LOSS_CQL: Metric = m("losses/cql", "conservative penalty term");
/// Dynamics-ensemble training loss.
pub const LOSS_DYNAMICS: Metric = m("losses/dynamics", "dynamics ensemble training loss");
/// Dynamics-ensemble hold-out loss (MSE of the elites).
pub const LOSS_DYNAMICS_HOLDOUT: Metric = m("losses/dynamics_holdout", "dynamics ensemble hold-out MSE");
/// Context encoder/decoder loss (ReLCE).
pub const LOSS_ENCODER: Metric = m("losses/encoder", "context encoder + decoder prediction loss");
/// The encoder's one-step prediction loss (ReLCE).
pub const LOSS_ENCODER_ONE_STEP: Metric = m("losses/encoder_one_step", "decoder one-step MSE on normalised Δs");
/// The encoder's K-step open-loop rollout loss (ReLCE).
pub const LOSS_ENCODER_ROLLOUT: Metric =
    m("losses/encoder_rollout", "γ^k-weighted K-step rollout MSE on normalised Δs");
/// The encoder's consistency loss (ReLCE): −mean cosine similarity of latents of one episode, times N.
pub const LOSS_CONSISTENCY: Metric = m("losses/consistency", "latent consistency loss (−N at perfect alignment)");
/// Entropy temperature α.
pub const ALPHA: Metric = m("values/alpha", "entropy temperature");
/// Mean Q value over the batch.
pub const Q_MEAN: Metric = m("values/q_mean", "mean Q value over the batch");
/// Loss of the toy job (`relce-gpu toy`), a squared distance.
pub const TOY_LOSS: Metric = m("losses/toy", "toy job: squared distance of the weights to the target");
/// Score of the toy job's evaluation.
pub const TOY_SCORE: Metric = m("charts/toy_score", "toy job: evaluation score");
/// TD3+BC / Adaptive BC: the behaviour-cloning term of the actor loss, mean (π(s) − a)².
pub const BC_MSE: Metric = m("losses/bc", "behaviour-cloning MSE between policy and dataset actions");
/// Adaptive BC: the behaviour-cloning weight α after the latest training episode.
pub const BC_ALPHA: Metric = m("values/bc_alpha", "behaviour-cloning weight α of TD3+BC / Adaptive BC");
/// IQL's value loss (IQL, PEX): mean expectile loss of min Q'(s, a) − V(s).
pub const LOSS_VALUE: Metric = m("losses/value", "value expectile loss, mean over the batch");
/// PEARL: the encoder's information bottleneck, kl_lambda·Σ_tasks KL(q(z|c) ‖ N(0, I)).
pub const LOSS_KL: Metric = m("losses/kl", "PEARL: KL of the task posteriors to the prior, times kl_lambda");
