//! Vectorised stepping: identical results whatever the thread count, each environment equal to a
//! standalone `Env` with the same seed and index, and auto-reset returning the final observation apart.

use relce_gpu::env::{Env, EnvConfig, HostStream, PerturbationSpec, Task, VecEnv};

/// Everything a run produces, for comparing runs bit for bit.
#[derive(Debug, PartialEq)]
struct Trace {
    obs: Vec<Vec<f64>>,
    rewards: Vec<Vec<f64>>,
    flags: Vec<(Vec<bool>, Vec<bool>)>,
    finals: Vec<(usize, Vec<f64>)>,
    episodes: Vec<(usize, f64, u32, f64, f64)>,
}

fn run(task: Task, n_envs: usize, threads: usize, steps: usize) -> Trace {
    let config = EnvConfig { models_dir: None, perturbation: PerturbationSpec::training(task), per_env: Vec::new() };
    let mut v = VecEnv::new(task, &config, 17, n_envs, threads).unwrap();
    let mut rng = HostStream::with_id(99, 0);
    let mut trace =
        Trace { obs: vec![v.obs().to_vec()], rewards: vec![], flags: vec![], finals: vec![], episodes: vec![] };
    for _ in 0..steps {
        let actions: Vec<f64> = (0..n_envs * task.act_dim()).map(|_| rng.uniform_f64(-1.0, 1.0)).collect();
        let s = v.step(&actions).unwrap();
        trace.obs.push(s.obs.to_vec());
        trace.rewards.push(s.reward.to_vec());
        trace.flags.push((s.terminated.to_vec(), s.truncated.to_vec()));
        trace.finals.extend(s.final_obs.iter().cloned());
        trace.episodes.extend(
            s.episodes
                .iter()
                .map(|(i, e)| (*i, e.episode_return, e.length, e.perturbation.mass, e.perturbation.damping)),
        );
    }
    trace
}

#[test]
fn same_seed_gives_the_same_trajectories_whatever_the_thread_count() {
    let one = run(Task::Hopper, 5, 1, 150);
    assert!(!one.episodes.is_empty(), "random hopper episodes should end within 150 steps");
    assert_eq!(one, run(Task::Hopper, 5, 2, 150));
    assert_eq!(one, run(Task::Hopper, 5, 3, 150));
    assert_eq!(one, run(Task::Hopper, 5, 8, 150));
    let other_seed = {
        let config = EnvConfig { models_dir: None, perturbation: PerturbationSpec::nominal(), per_env: Vec::new() };
        VecEnv::new(Task::Hopper, &config, 18, 5, 1).unwrap().obs().to_vec()
    };
    assert_ne!(one.obs[0], other_seed);
}

#[test]
fn pendulum_and_cheetah_are_thread_count_independent_too() {
    assert_eq!(run(Task::InvertedPendulum, 3, 1, 60), run(Task::InvertedPendulum, 3, 2, 60));
    assert_eq!(run(Task::HalfCheetah, 2, 1, 30), run(Task::HalfCheetah, 2, 2, 30));
}

#[test]
fn each_environment_matches_a_standalone_env_and_auto_resets() {
    let task = Task::Hopper;
    let config = EnvConfig { models_dir: None, perturbation: PerturbationSpec::training(task), per_env: Vec::new() };
    let n = 3;
    let mut v = VecEnv::new(task, &config, 5, n, 2).unwrap();
    let mut singles: Vec<Env> = (0..n as u32).map(|i| Env::new(task, &config, 5, i).unwrap()).collect();
    for (i, e) in singles.iter_mut().enumerate() {
        assert_eq!(e.reset(), &v.obs()[i * 11..(i + 1) * 11]);
    }
    let mut rng = HostStream::with_id(1, 0);
    let mut resets = 0;
    for _ in 0..200 {
        let actions: Vec<f64> = (0..n * 3).map(|_| rng.uniform_f64(-1.0, 1.0)).collect();
        let s = v.step(&actions).unwrap();
        let (obs, reward, terminated, truncated) =
            (s.obs.to_vec(), s.reward.to_vec(), s.terminated.to_vec(), s.truncated.to_vec());
        let (final_obs, episodes) = (s.final_obs.to_vec(), s.episodes.to_vec());
        for (i, e) in singles.iter_mut().enumerate() {
            let one = e.step(&actions[i * 3..(i + 1) * 3]).unwrap();
            assert_eq!(reward[i], one.reward);
            assert_eq!((terminated[i], truncated[i]), (one.terminated, one.truncated));
            if one.terminated || one.truncated {
                resets += 1;
                // final observation comes apart, the batch holds the next episode's first observation
                let last = final_obs.iter().find(|(j, _)| *j == i).expect("final obs of the ended episode");
                assert_eq!(last.1, one.obs);
                let (_, summary) = episodes.iter().find(|(j, _)| *j == i).unwrap();
                assert_eq!(summary, &e.episode_summary());
                assert_eq!(e.reset(), &obs[i * 11..(i + 1) * 11]);
                assert_eq!(v.envs()[i].perturbation(), e.perturbation());
            } else {
                assert_eq!(&obs[i * 11..(i + 1) * 11], &one.obs[..]);
                assert!(final_obs.iter().all(|(j, _)| *j != i));
            }
        }
    }
    assert!(resets >= 3, "should see auto-resets, saw {resets}");
}

#[test]
fn a_nan_action_in_one_environment_reports_that_environment() {
    let config = EnvConfig::default();
    let mut v = VecEnv::new(Task::Hopper, &config, 0, 3, 2).unwrap();
    let mut actions = vec![0.0; 9];
    actions[7] = f64::NAN;
    let err = v.step(&actions).unwrap_err().to_string();
    assert!(err.contains("NaN") && err.contains("component 1") && err.contains("step 1"), "{err}");
}

#[test]
fn restored_random_streams_reproduce_the_next_episodes() {
    // Reset observations (qpos0 + noise) and perturbations depend only on the streams, so after restoring
    // a mid-run state into a run with another seed, every environment's next resets must agree.
    let config =
        EnvConfig { models_dir: None, perturbation: PerturbationSpec::training(Task::Hopper), per_env: Vec::new() };
    let next_resets = |v: &mut VecEnv| {
        let mut per_env: Vec<Vec<(Vec<f64>, f64, f64)>> = vec![vec![]; v.len()];
        while per_env.iter().any(|r| r.len() < 3) {
            let ended: Vec<usize> =
                v.step(&[1.0, -1.0, 1.0, 1.0, -1.0, 1.0]).unwrap().episodes.iter().map(|e| e.0).collect();
            for i in ended {
                let p = v.envs()[i].perturbation();
                per_env[i].push((v.obs()[i * 11..(i + 1) * 11].to_vec(), p.mass, p.damping));
            }
        }
        per_env.iter_mut().for_each(|r| r.truncate(3));
        per_env
    };
    let mut a = VecEnv::new(Task::Hopper, &config, 3, 2, 1).unwrap();
    next_resets(&mut a);
    let saved = serde_json::to_string(&a.rng_states()).unwrap();
    let want = next_resets(&mut a);
    let mut b = VecEnv::new(Task::Hopper, &config, 99, 2, 2).unwrap();
    b.set_rng_states(serde_json::from_str(&saved).unwrap()).unwrap();
    assert_eq!(next_resets(&mut b), want);
    assert!(b.set_rng_states(vec![]).is_err());
}
