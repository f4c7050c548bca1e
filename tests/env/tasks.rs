//! Task semantics against SPEC.md §2: observation layout, reward recomputed from states, termination at
//! the exact thresholds, truncation at 1000 steps, reset noise, action scaling/clipping, D4RL scores.

use relce_gpu::env::{HostStream, MAX_EPISODE_STEPS, Task};

use super::{assert_close, env};

fn random_action(rng: &mut HostStream, n: usize) -> Vec<f64> {
    (0..n).map(|_| rng.uniform_f64(-1.0, 1.0)).collect()
}

#[test]
fn observation_is_the_documented_slice_of_qpos_and_qvel() {
    for task in Task::ALL {
        let mut e = env(task, 1);
        let mut rng = HostStream::with_id(9, 0);
        for _ in 0..30 {
            let step = e.step(&random_action(&mut rng, task.act_dim())).unwrap();
            let (qpos, qvel) = (e.qpos().to_vec(), e.qvel().to_vec());
            let want: Vec<f64> = match task {
                Task::Hopper | Task::Walker2d => {
                    qpos[1..].iter().copied().chain(qvel.iter().map(|v| v.clamp(-10.0, 10.0))).collect()
                }
                Task::HalfCheetah => qpos[1..].iter().chain(&qvel).copied().collect(),
                Task::InvertedPendulum => qpos.iter().chain(&qvel).copied().collect(),
            };
            assert_eq!(step.obs.len(), task.obs_dim());
            assert_eq!(step.obs, want, "{task} observation");
            if step.terminated || step.truncated {
                e.reset();
            }
        }
    }
}

#[test]
fn hopper_and_walker_clip_velocities_in_the_observation_but_cheetah_does_not() {
    for (task, clipped) in [(Task::Hopper, true), (Task::Walker2d, true), (Task::HalfCheetah, false)] {
        let mut e = env(task, 0);
        let qpos = e.qpos().to_vec();
        let mut qvel = vec![0.0; qpos.len()];
        qvel[0] = 25.0;
        qvel[3] = -12.5;
        let obs = e.set_state(&qpos, &qvel).unwrap().to_vec();
        let v = &obs[qpos.len() - 1..];
        let want = if clipped { [10.0, -10.0] } else { [25.0, -12.5] };
        assert_eq!([v[0], v[3]], want, "{task}");
    }
}

#[test]
fn reward_is_recomputed_from_the_states() {
    for task in Task::ALL {
        let mut e = env(task, 2);
        let mut rng = HostStream::with_id(5, 0);
        let dt = e.dt();
        for _ in 0..40 {
            let action = random_action(&mut rng, task.act_dim());
            let x_before = e.qpos()[0];
            let step = e.step(&action).unwrap();
            let x_after = e.qpos()[0];
            // For ctrlrange [-1, 1] the applied control is the action itself.
            let sq: f64 = action.iter().map(|a| a * a).sum();
            let want = match task {
                Task::Hopper | Task::Walker2d => (x_after - x_before) / dt + 1.0 - 1e-3 * sq,
                Task::HalfCheetah => (x_after - x_before) / dt - 0.1 * sq,
                Task::InvertedPendulum => 1.0,
            };
            assert!((step.reward - want).abs() < 1e-12, "{task}: reward {} vs recomputed {want}", step.reward);
            if step.terminated || step.truncated {
                e.reset();
            }
        }
    }
}

#[test]
fn dt_is_timestep_times_frame_skip() {
    let want =
        [(Task::Hopper, 0.008), (Task::Walker2d, 0.008), (Task::HalfCheetah, 0.05), (Task::InvertedPendulum, 0.04)];
    for (task, dt) in want {
        let e = env(task, 0);
        assert!((e.dt() - dt).abs() < 1e-15, "{task} dt {}", e.dt());
        // frame_skip MuJoCo steps per env step
        let mut e = e;
        let t0 = e.sim().time();
        e.step(&vec![0.0; task.act_dim()]).unwrap();
        assert!((e.sim().time() - t0 - dt).abs() < 1e-12, "{task} simulated time per step");
    }
}

#[test]
fn hopper_terminates_exactly_at_its_thresholds() {
    let t = Task::Hopper;
    let up = |h: f64, a: f64| [0.0, h, a, 0.0, 0.0, 0.0];
    let still = [0.0; 6];
    assert!(!t.is_terminated(&up(1.25, 0.0), &still));
    assert!(t.is_terminated(&up(0.7, 0.0), &still), "height 0.7 is not > 0.7");
    assert!(!t.is_terminated(&up(0.7 + 1e-12, 0.0), &still));
    assert!(t.is_terminated(&up(1.25, 0.2), &still), "|angle| 0.2 is not < 0.2");
    assert!(t.is_terminated(&up(1.25, -0.2), &still));
    assert!(!t.is_terminated(&up(1.25, 0.2 - 1e-12), &still));
    // |state_vector[2:]| < 100: qpos[2..] and the unclipped qvel, including the root x velocity.
    let mut q = up(1.25, 0.0);
    q[3] = 100.0;
    assert!(t.is_terminated(&q, &still));
    q[3] = 99.999;
    assert!(!t.is_terminated(&q, &still));
    q[0] = 1e6; // root x is not bounded
    assert!(!t.is_terminated(&q, &still));
    let mut v = still;
    v[0] = -100.0;
    assert!(t.is_terminated(&up(1.25, 0.0), &v));
    v[0] = f64::NAN;
    assert!(t.is_terminated(&up(1.25, 0.0), &v));
    let mut q = up(1.25, 0.0);
    q[0] = f64::INFINITY;
    assert!(t.is_terminated(&q, &still), "non-finite state");
}

#[test]
fn walker_terminates_exactly_at_its_thresholds() {
    let t = Task::Walker2d;
    let q = |h: f64, a: f64| [0.0, h, a, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    let v = [0.0; 9];
    assert!(!t.is_terminated(&q(1.25, 0.0), &v));
    assert!(t.is_terminated(&q(0.8, 0.0), &v));
    assert!(!t.is_terminated(&q(0.8 + 1e-12, 0.0), &v));
    assert!(t.is_terminated(&q(2.0, 0.0), &v));
    assert!(!t.is_terminated(&q(2.0 - 1e-12, 0.0), &v));
    assert!(t.is_terminated(&q(1.25, 1.0), &v));
    assert!(t.is_terminated(&q(1.25, -1.0), &v));
    assert!(!t.is_terminated(&q(1.25, -1.0 + 1e-12), &v));
    // no finiteness or |s| < 100 check in the real env
    let mut big = v;
    big[4] = 1e4;
    assert!(!t.is_terminated(&q(1.25, 0.0), &big));
}

#[test]
fn pendulum_terminates_beyond_0_2_and_cheetah_never() {
    let t = Task::InvertedPendulum;
    assert!(!t.is_terminated(&[0.0, 0.2], &[0.0, 0.0]), "|angle| 0.2 is still alive (<= 0.2)");
    assert!(!t.is_terminated(&[0.0, -0.2], &[0.0, 0.0]));
    assert!(t.is_terminated(&[0.0, 0.2 + 1e-12], &[0.0, 0.0]));
    assert!(t.is_terminated(&[0.0, 0.0], &[f64::NAN, 0.0]));
    assert!(!Task::HalfCheetah.is_terminated(&[0.0, -5.0, 3.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], &[1e9; 9]));
}

#[test]
fn environment_reports_termination_from_the_state_it_reached() {
    let mut e = env(Task::Hopper, 3);
    let mut qpos = e.qpos().to_vec();
    qpos[1] = 0.5; // below the 0.7 height threshold, and it stays there for one step
    let qvel = vec![0.0; 6];
    e.set_state(&qpos, &qvel).unwrap();
    let step = e.step(&[0.0; 3]).unwrap();
    assert!(step.terminated && !step.truncated);
    assert!(e.is_done());
    let err = e.step(&[0.0; 3]).unwrap_err().to_string();
    assert!(err.contains("call reset"), "{err}");
    let summary = e.episode_summary();
    assert!(summary.terminated && !summary.truncated && summary.length == 1);
}

#[test]
fn halfcheetah_is_truncated_at_exactly_1000_steps() {
    let mut e = env(Task::HalfCheetah, 4);
    for t in 1..=MAX_EPISODE_STEPS {
        let step = e.step(&[0.0; 6]).unwrap();
        assert!(!step.terminated);
        assert_eq!(step.truncated, t == MAX_EPISODE_STEPS, "step {t}");
    }
    assert!(e.is_done());
    let s = e.episode_summary();
    assert_eq!((s.length, s.truncated, s.terminated), (1000, true, false));
}

#[test]
fn reset_noise_has_the_documented_scale() {
    for (task, half_width) in [(Task::Hopper, 5e-3), (Task::Walker2d, 5e-3), (Task::InvertedPendulum, 0.01)] {
        let e = env(task, 11);
        let qpos0 = e.sim().model().qpos0().to_vec();
        let dq: Vec<f64> = e.qpos().iter().zip(&qpos0).map(|(q, q0)| q - q0).collect();
        assert!(dq.iter().all(|d| d.abs() < half_width) && dq.iter().any(|d| *d != 0.0), "{task} qpos noise {dq:?}");
        assert!(e.qvel().iter().all(|v| v.abs() < half_width && *v != 0.0), "{task} qvel noise {:?}", e.qvel());
    }
    // halfcheetah: qpos U(±0.1), qvel 0.1·N(0,1): over many resets the velocity spread is about 0.1.
    let mut e = env(Task::HalfCheetah, 12);
    let mut vs = Vec::new();
    for _ in 0..200 {
        e.reset();
        assert!(e.qpos().iter().zip(e.sim().model().qpos0()).all(|(q, q0)| (q - q0).abs() < 0.1));
        vs.extend_from_slice(e.qvel());
    }
    let std = (vs.iter().map(|v| v * v).sum::<f64>() / vs.len() as f64).sqrt();
    assert!((std - 0.1).abs() < 0.01, "cheetah qvel noise std {std}");
}

#[test]
fn same_seed_gives_the_same_reset_and_different_seeds_differ() {
    let a = env(Task::Hopper, 7).qpos().to_vec();
    let b = env(Task::Hopper, 7).qpos().to_vec();
    let c = env(Task::Hopper, 8).qpos().to_vec();
    assert_eq!(a, b);
    assert_ne!(a, c);
}

#[test]
fn pendulum_maps_actions_linearly_onto_ctrlrange_and_clips() {
    let mut e = env(Task::InvertedPendulum, 0);
    let cases = [(0.5, 1.5, 0), (-1.0, -3.0, 0), (0.0, 0.0, 0), (2.0, 3.0, 1), (f64::NEG_INFINITY, -3.0, 1)];
    for (action, ctrl, clipped) in cases {
        let step = e.step(&[action]).unwrap();
        assert_eq!(e.sim().ctrl(), &[ctrl], "action {action}");
        assert_eq!(step.clipped, clipped, "action {action}");
        if step.terminated {
            e.reset();
        }
    }
}

#[test]
fn out_of_range_actions_are_clipped_and_counted() {
    let mut e = env(Task::Hopper, 0);
    let step = e.step(&[1.5, -0.3, f64::INFINITY]).unwrap();
    assert_eq!(step.clipped, 2);
    // D4RL's NormalizedBoxEnv map lb + (a + 1)/2·(ub − lb), evaluated as written (not the identity).
    assert_eq!(e.sim().ctrl(), &[1.0, -1.0 + (-0.3 + 1.0) * 0.5 * 2.0, 1.0]);
    assert_eq!(e.episode_summary().clipped_actions, 2);
}

#[test]
fn nan_action_is_an_error_with_the_step_number_and_changes_nothing() {
    let mut e = env(Task::Walker2d, 0);
    e.step(&[0.0; 6]).unwrap();
    e.step(&[0.0; 6]).unwrap();
    let (qpos, qvel) = (e.qpos().to_vec(), e.qvel().to_vec());
    let err = e.step(&[0.0, 0.0, f64::NAN, 0.0, 0.0, 0.0]).unwrap_err().to_string();
    assert!(
        err.contains("walker2d") && err.contains("NaN") && err.contains("step 3") && err.contains("component 2"),
        "{err}"
    );
    assert_eq!((e.qpos(), e.qvel()), (&qpos[..], &qvel[..]));
    assert_eq!(e.episode_step(), 2);
    e.step(&[0.0; 6]).unwrap();
}

#[test]
fn d4rl_normalised_scores_use_the_reference_returns() {
    assert_close(
        "scores",
        &[
            Task::Hopper.normalized_score(3234.3),
            Task::Hopper.normalized_score(-20.272305),
            Task::HalfCheetah.normalized_score(12135.0),
            Task::Walker2d.normalized_score(1.629008),
            Task::InvertedPendulum.normalized_score(1000.0),
            Task::InvertedPendulum.normalized_score(250.0),
        ],
        &[100.0, 0.0, 100.0, 0.0, 100.0, 25.0],
        1e-9,
    );
    let mid = Task::Hopper.normalized_score(1_607.013_847_5);
    assert!((mid - 50.0).abs() < 1e-6, "{mid}");
}

#[test]
fn random_actions_never_produce_nan() {
    for task in Task::ALL {
        let mut e = env(task, 21);
        let mut rng = HostStream::with_id(21, 1);
        let mut episodes = 0;
        for _ in 0..3000 {
            let step = e.step(&random_action(&mut rng, task.act_dim())).unwrap();
            assert!(step.obs.iter().all(|v| v.is_finite()) && step.reward.is_finite(), "{task}: {step:?}");
            assert!(e.qpos().iter().chain(e.qvel()).all(|v| v.is_finite()));
            if step.terminated || step.truncated {
                e.reset();
                episodes += 1;
            }
        }
        assert!(episodes >= 1, "{task}: should finish an episode in 3000 random steps");
        assert_eq!(e.sim().bad_qacc_warnings(), 0, "{task}: MuJoCo flagged an unstable state");
    }
}

#[test]
fn state_reset_gives_the_same_trajectories_as_mj_reset_data() {
    use relce_gpu::env::task::ResetNoise;
    use relce_gpu::env::{ENV_STREAM_BASE, Model, Simulation, model_path};
    // Replays each task's episode protocol by hand on a Simulation reset with mj_resetData (gym's
    // sim.reset()) and checks the environment, which resets only the state variables, bit for bit.
    for task in Task::ALL {
        let seed = 31;
        let mut e = env(task, seed);
        let mut sim = Simulation::new(Model::from_xml_file(&model_path(task, None)).unwrap()).unwrap();
        let mut noise = HostStream::with_id(seed, ENV_STREAM_BASE);
        let mut reset = |sim: &mut Simulation| {
            sim.reset();
            let (half, normal) = match task.reset_noise() {
                ResetNoise::Uniform { qpos, qvel } => (qpos, (false, qvel)),
                ResetNoise::UniformNormal { qpos, qvel_std } => (qpos, (true, qvel_std)),
            };
            for q in sim.qpos_mut() {
                *q += noise.uniform_f64(-half, half);
            }
            for v in sim.qvel_mut() {
                *v += if normal.0 { normal.1 * noise.normal_f64() } else { noise.uniform_f64(-normal.1, normal.1) };
            }
            sim.forward();
        };
        reset(&mut sim);
        assert_eq!((e.qpos(), e.qvel()), (sim.qpos(), sim.qvel()), "{task} first reset");
        let mut rng = HostStream::with_id(3, 0);
        let ranges: Vec<f64> = sim.model().actuator_ctrlrange().to_vec();
        let mut episodes = 0;
        for t in 0..2000 {
            let action = random_action(&mut rng, task.act_dim());
            let step = e.step(&action).unwrap();
            for (i, (c, a)) in sim.ctrl_mut().iter_mut().zip(&action).enumerate() {
                let (lb, ub) = (ranges[2 * i], ranges[2 * i + 1]);
                *c = (lb + (a + 1.0) * 0.5 * (ub - lb)).clamp(lb, ub);
            }
            for _ in 0..task.frame_skip() {
                sim.step();
            }
            assert_eq!((e.qpos(), e.qvel()), (sim.qpos(), sim.qvel()), "{task} step {t}");
            if step.terminated || step.truncated {
                e.reset();
                reset(&mut sim);
                episodes += 1;
                assert_eq!((e.qpos(), e.qvel()), (sim.qpos(), sim.qvel()), "{task} reset after step {t}");
            }
        }
        assert!(episodes >= 1 || task == Task::HalfCheetah, "{task}: should reset at least once");
    }
}
