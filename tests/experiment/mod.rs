//! Experiments (issue 26): the plan of the shipped experiment files, the local executor (resume after
//! SIGINT and after a killed job, bit-identical to an uninterrupted sweep) and `sweep status` on
//! hand-made run trees.

mod local;
mod plan;
mod status;

use std::path::{Path, PathBuf};

/// The repository's directory of `name` (`configs`, `experiments`).
pub fn shipped(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(name)
}

/// Stage overrides that make the InvertedPendulum pipeline's stages run in about a second each (SAC
/// replay of 600 steps, one tiny COMBO epoch, ReLCE of `relce_steps` with checkpoints every 150, RNN
/// SAC of 200 steps with hidden width 8).
fn tiny_sets(relce_steps: u64) -> String {
    format!(
        r#"[set]
dataset = ["collect.train_steps=600", "collect.warmup_steps=300", "collect.eval_interval=300", "collect.eval_episodes=1", "collect.rollout_envs=2", "sac.hidden=[16, 16]", "sac.batch=32", "run.checkpoint_interval=300", "run.log_interval=100"]
combo = ["dynamics.hidden=[16, 16]", "dynamics.weight_decays=[2.5e-5, 5e-5, 1e-4]", "dynamics.max_epochs=2", "combo.hidden=[16, 16]", "combo.num_repeat_actions=2", "train.epochs=1", "train.steps_per_epoch=50", "train.rollout_freq=50", "train.rollout_batch=200", "train.eval_episodes=1", "run.checkpoint_interval=50", "run.log_interval=25"]
relce = ["encoder.context=3", "encoder.horizon=2", "encoder.kernels=[2, 1]", "encoder.batch=16", "encoder.token_width=4", "encoder.latent_dim=4", "encoder.decoder_hidden=[16]", "residual.hidden=[16, 16]", "online.total_steps={relce_steps}", "online.warmup_episodes=1", "online.eval_every=150", "online.eval_episodes=2", "run.checkpoint_interval=150", "run.log_interval=50"]
rnn-sac = ["online.total_steps=200", "online.eval_every=100", "online.eval_episodes=1", "rnn_sac.gru_hidden=8", "rnn_sac.hidden=[8]", "rnn_sac.seq_len=4", "rnn_sac.batch=2", "rnn_sac.initial_episodes=1", "rnn_sac.buffer_capacity=1000"]
"#
    )
}

/// Writes `<dir>/<name>.toml`: ReLCE and RNN SAC on InvertedPendulum with `seeds`, tiny budgets, runs
/// in `<dir>/<name>-runs`, datasets looked for in `<dir>/data`.
pub fn write_tiny(dir: &Path, name: &str, seeds: &[u64], relce_steps: u64) -> PathBuf {
    let seeds: Vec<String> = seeds.iter().map(u64::to_string).collect();
    let text = format!(
        "[experiment]\nmethods = [\"relce\", \"rnn-sac\"]\ntasks = [\"invertedpendulum-replay\"]\nseeds = [{}]\n\
         device = \"cpu\"\nruns_root = {:?}\npipelines = {:?}\ndata_dir = {:?}\n\n{}",
        seeds.join(", "),
        dir.join(format!("{name}-runs")),
        shipped("configs"),
        dir.join("data"),
        tiny_sets(relce_steps)
    );
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(&path, text).expect("should write the experiment");
    path
}
