//! The online evaluation protocol every method shares (`algo::online`, issue 26): periodic
//! evaluations draw fresh dynamics per evaluation and every method of a seed meets the same draws;
//! the final evaluation spreads its episodes evenly over the training MDPs with initial states of
//! the seed only, writes `final_eval.csv` and logs its mean; a stop during it is redone on resume.
//! Checked on RNN SAC and PEARL (both trained from scratch, no offline stage), tiny budgets.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use relce_gpu::algo::online::{Protocol, eval_seed_at, final_eval_seed};
use relce_gpu::env::{EnvConfig, PerturbationSpec, Task, VecEnv};
use relce_gpu::run::log::{EvalEpisode, read_eval_csv};

use super::stops::Job;
use crate::runs::{assert_exit, assert_runs_identical, bin, scratch, stderr};

const STEPS: u64 = 200;

/// Counts of each (mass, damping) pair among `pairs`, keyed by their bits.
fn counts(pairs: impl Iterator<Item = (f64, f64)>) -> BTreeMap<(u64, u64), usize> {
    let mut c = BTreeMap::new();
    for (m, d) in pairs {
        *c.entry((m.to_bits(), d.to_bits())).or_insert(0) += 1;
    }
    c
}

#[test]
fn the_final_grid_spreads_episodes_evenly_over_the_training_mdps() {
    // Hopper-style tasks: 4 episodes for each of SPEC's 25 (mass, damping) pairs.
    let hopper = PerturbationSpec::training(Task::Hopper).spread(100);
    let c = counts(hopper.iter().map(|p| (p.mass, p.damping)));
    let ratios: [f64; 5] = [0.75, 0.85, 1.0, 1.15, 1.25];
    let want: BTreeMap<(u64, u64), usize> =
        ratios.iter().flat_map(|m| ratios.iter().map(move |d| ((m.to_bits(), d.to_bits()), 4))).collect();
    assert_eq!(c, want, "hopper grid");
    assert!(hopper.iter().all(|p| p.friction == 1.0 && p.foot == 1.0));
    // The pendulum: its 8 masses round-robin, 13 each for the first four, 12 for the others.
    let masses = Task::InvertedPendulum.training_mass_ratios();
    let pendulum = PerturbationSpec::training(Task::InvertedPendulum).spread(100);
    let per_mass: Vec<usize> = masses.iter().map(|m| pendulum.iter().filter(|p| p.mass == *m).count()).collect();
    assert_eq!(per_mass, [13, 13, 13, 13, 12, 12, 12, 12], "pendulum split over {masses:?}");
    assert!(pendulum.iter().all(|p| p.damping == 1.0));
    // A fixed `online.perturbation` is the final evaluation's one MDP.
    let fixed = Protocol { perturbation: "mass=1.5,damping=0.8".into(), final_episodes: 7, ..Protocol::default() };
    let config = fixed.final_env_config(Task::Walker2d).unwrap();
    assert_eq!(config.per_env.len(), 7);
    assert!(config.per_env.iter().all(|p| (p.mass, p.damping) == (1.5, 0.8)), "{:?}", config.per_env);
}

#[test]
fn a_vectorised_environment_runs_each_environment_under_its_fixed_perturbation() {
    let protocol = Protocol { final_episodes: 10, ..Protocol::default() };
    let config = protocol.final_env_config(Task::InvertedPendulum).unwrap();
    let envs = VecEnv::new(Task::InvertedPendulum, &config, 3, 10, 2).unwrap();
    let got: Vec<f64> = envs.envs().iter().map(|e| e.perturbation().mass).collect();
    let want: Vec<f64> = config.per_env.iter().map(|p| p.mass).collect();
    assert_eq!(got, want);
    // One fixed perturbation per environment, or none.
    let err = VecEnv::new(Task::InvertedPendulum, &config, 3, 4, 1).unwrap_err().to_string();
    assert!(err.contains("10 fixed perturbations given for 4 environments"), "{err}");
    let nominal = EnvConfig::default();
    assert!(VecEnv::new(Task::InvertedPendulum, &nominal, 3, 4, 1).is_ok());
}

#[test]
fn evaluation_seeds_depend_on_the_step_and_the_final_one_on_the_seed_only() {
    assert_eq!(eval_seed_at(4, 100), eval_seed_at(4, 100));
    assert_ne!(eval_seed_at(4, 0), eval_seed_at(4, 100));
    assert_ne!(eval_seed_at(4, 100), eval_seed_at(5, 100));
    assert_ne!(final_eval_seed(4), final_eval_seed(5));
    assert_ne!(final_eval_seed(4), eval_seed_at(4, 0));
}

fn run_section(algo: &str, task: &str, extra_online: &str) -> String {
    format!(
        "[run]\ntask = \"{task}\"\nalgo = \"{algo}\"\nseed = 6\ndevice = \"cpu\"\n\
         log_interval = 50\ncheckpoint_interval = 100\nkeep_last = 100\n\n\
         [online]\ntotal_steps = {STEPS}\neval_every = 100\neval_episodes = 10\nperturbation = \"random\"\n\
         {extra_online}\n"
    )
}

/// RNN SAC from scratch (the tiny agent of the RNN SAC tests).
fn rnn_config(dir: &Path, extra_online: &str) -> PathBuf {
    let text = run_section("rnn-sac", "invertedpendulum", extra_online)
        + "[rnn_sac]\naction_embed = 4\nobs_embed = 4\ngru_hidden = 8\nactor_obs_embed = 4\ncritic_embed = 6\n\
           hidden = [16, 16]\nseq_len = 8\nbatch = 4\nbuffer_capacity = 2000\ninitial_episodes = 3\n";
    let path = dir.join("rnn-sac.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// PEARL from scratch (the tiny agent of the PEARL tests).
fn pearl_config(dir: &Path) -> PathBuf {
    let text = run_section("pearl", "invertedpendulum-replay", "")
        + "[pearl]\nencoder_hidden = [16]\nhidden = [16, 16]\nmeta_batch = 4\nbatch = 16\ncontext_batch = 8\n\
           initial_steps = 150\nupdates_per_step = 0.5\n";
    let path = dir.join("pearl.toml");
    std::fs::write(&path, text).unwrap();
    path
}

fn job(command: &str, config: &Path, run_dir: &Path, extra: &[&str]) -> std::process::Command {
    let mut cmd = bin();
    cmd.arg(command).arg("--config").arg(config).arg("--run-dir").arg(run_dir).args(extra);
    cmd
}

/// Per evaluation step, its episodes' (mass ratio, seed).
fn draws(rows: &[(u64, EvalEpisode)]) -> BTreeMap<u64, Vec<(u64, Option<u64>)>> {
    let mut by_step: BTreeMap<u64, Vec<(u64, Option<u64>)>> = BTreeMap::new();
    for (step, e) in rows {
        by_step.entry(*step).or_default().push((e.mass_ratio.unwrap().to_bits(), e.seed));
    }
    by_step
}

/// The columns of `final_eval.csv` that name an episode's MDP and start: (step, episode, mass, damping, seed).
fn final_keys(run: &Path) -> Vec<(u64, u64, u64, u64, Option<u64>)> {
    read_eval_csv(&run.join("final_eval.csv"))
        .unwrap()
        .into_iter()
        .map(|(s, e)| (s, e.episode, e.mass_ratio.unwrap().to_bits(), e.damping_ratio.unwrap().to_bits(), e.seed))
        .collect()
}

/// The one value of `column` in a run's progress.csv, with its row's step.
fn only_value(run: &Path, column: &str) -> (u64, f64) {
    let progress = std::fs::read_to_string(run.join("progress.csv")).unwrap();
    let header: Vec<&str> = progress.lines().next().unwrap().split(',').collect();
    let k = header.iter().position(|h| *h == column).unwrap_or_else(|| panic!("no column {column}"));
    let values: Vec<(u64, f64)> = progress
        .lines()
        .skip(1)
        .filter_map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            Some((f[0].parse().ok()?, f[k].parse().ok()?))
        })
        .collect();
    assert_eq!(values.len(), 1, "{column} logged once: {values:?}");
    values[0]
}

#[test]
fn methods_of_a_seed_meet_the_same_fresh_evaluations_and_the_same_final_grid() {
    let dir = scratch("protocol");
    let (rnn, pearl) = (dir.join("rnn-sac"), dir.join("pearl"));
    assert_exit(&job("rnn-sac", &rnn_config(&dir, ""), &rnn, &[]).output().unwrap(), 0);
    let out = job("pearl", &pearl_config(&dir), &pearl, &[]).output().unwrap();
    assert_exit(&out, 0);
    assert!(stderr(&out).contains("final evaluation: 100 episodes over the 8 MDPs of `random`"), "{}", stderr(&out));

    // Periodic evaluations: each its own draws (seeds and masses), the same for both methods.
    let rnn_draws = draws(&read_eval_csv(&rnn.join("eval.csv")).unwrap());
    assert_eq!(rnn_draws.keys().copied().collect::<Vec<_>>(), [0, 100, 200]);
    let evaluations: Vec<&Vec<(u64, Option<u64>)>> = rnn_draws.values().collect();
    for (i, a) in evaluations.iter().enumerate() {
        for b in &evaluations[i + 1..] {
            let masses = |v: &Vec<(u64, Option<u64>)>| v.iter().map(|x| x.0).collect::<Vec<_>>();
            assert_ne!(masses(a), masses(b), "two evaluations met the same perturbations");
            assert_ne!(a[0].1, b[0].1, "two evaluations share a seed");
        }
    }
    assert_eq!(draws(&read_eval_csv(&pearl.join("eval.csv")).unwrap()), rnn_draws, "PEARL's draws");

    // The final evaluation: the same MDPs and initial states for both, 100 episodes over 8 masses.
    let keys = final_keys(&rnn);
    assert_eq!(keys, final_keys(&pearl), "final_eval.csv keys differ between methods");
    assert_eq!(keys.len(), 100);
    assert!(keys.iter().all(|k| k.0 == STEPS && k.4 == Some(final_eval_seed(6))), "{:?}", &keys[..3]);
    let per_mass = counts(keys.iter().map(|k| (f64::from_bits(k.2), f64::from_bits(k.3))));
    let mut split: Vec<usize> = per_mass.values().copied().collect();
    split.sort_unstable();
    assert_eq!(split, [12, 12, 12, 12, 13, 13, 13, 13], "{per_mass:?}");
    // Its mean is logged once, in the last step's row.
    for run in [&rnn, &pearl] {
        let rows = read_eval_csv(&run.join("final_eval.csv")).unwrap();
        let mean = rows.iter().map(|(_, e)| e.normalized.unwrap()).sum::<f64>() / rows.len() as f64;
        let (step, logged) = only_value(run, "charts/final_normalized_return");
        assert_eq!(step, STEPS);
        assert!((logged - mean).abs() <= 1e-9 * mean.abs().max(1.0), "{}: logged {logged}, mean {mean}", run.display());
    }
}

#[test]
fn a_stop_during_the_final_evaluation_is_redone_on_resume() {
    let dir = scratch("protocol-stop");
    // 1000 episodes, so that the signal sent on the line before it lands inside it.
    let cfg = rnn_config(&dir, "final_episodes = 1000\n");
    let run = dir.join("run");
    assert_exit(&job("rnn-sac", &cfg, &run, &[]).output().unwrap(), 0);
    let reference = dir.join("reference");
    std::fs::rename(&run, &reference).unwrap();

    let stop = Job::spawn(job("rnn-sac", &cfg, &run, &[])).term_on("final evaluation: 1000 episodes");
    assert_eq!(stop.code, Some(3), "{}", stop.stderr);
    assert!(stop.stderr.contains("during an evaluation (1000 episodes of invertedpendulum)"), "{}", stop.stderr);
    assert!(!run.join("final_eval.csv").exists(), "a stopped final evaluation left its file");
    assert_exit(&job("rnn-sac", &cfg, &run, &["--resume", "auto"]).output().unwrap(), 0);
    assert_runs_identical(&reference, &run, STEPS);

    // A bad count is refused before anything runs, naming the key.
    let out = job("rnn-sac", &cfg, &dir.join("bad"), &["--set", "online.final_episodes=1001"]).output().unwrap();
    assert_exit(&out, 2);
    assert!(stderr(&out).contains("online.final_episodes"), "{}", stderr(&out));
}
