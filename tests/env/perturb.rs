//! Dynamics perturbation: per-episode ratios scale the model fields exactly and are restored from the
//! nominal values (ratio 1 is bit-identical to the compiled model); inertia scaling is a switch; friction
//! scales only sliding friction; foot length rebuilds the model with a longer capsule and changes the
//! dynamics.

use relce_gpu::env::{Model, Perturbation, PerturbationSpec, Ratio, Task, model_path};

use super::{assert_close, env_with};

fn nominal_model(task: Task) -> Model {
    Model::from_xml_file(&model_path(task, None)).unwrap()
}

fn scaled(values: &[f64], r: f64) -> Vec<f64> {
    values.iter().map(|v| v * r).collect()
}

#[test]
fn training_draws_scale_every_mass_and_damping_and_restore_them() {
    let nominal = nominal_model(Task::Hopper);
    let mut e = env_with(Task::Hopper, PerturbationSpec::training(Task::Hopper), 5);
    let mut seen = std::collections::BTreeSet::new();
    for _ in 0..200 {
        e.reset();
        let p = e.perturbation();
        let m = e.sim().model();
        assert_eq!(m.body_mass(), &scaled(nominal.body_mass(), p.mass)[..], "masses × {}", p.mass);
        assert_eq!(m.dof_damping(), &scaled(nominal.dof_damping(), p.damping)[..], "damping × {}", p.damping);
        assert_eq!(m.body_inertia(), nominal.body_inertia(), "inertia untouched by default");
        assert_eq!(m.geom_friction(), nominal.geom_friction());
        if p.mass == 1.0 && p.damping == 1.0 {
            assert_eq!(m.body_mass(), nominal.body_mass(), "ratio 1 restores the compiled masses bit for bit");
            assert_eq!(m.dof_damping(), nominal.dof_damping());
        }
        seen.insert(((p.mass * 100.0).round() as i64, (p.damping * 100.0).round() as i64));
    }
    // 25 equiprobable (mass, damping) pairs; 200 draws see (nearly) all of them.
    assert!(seen.len() >= 23, "saw only {} of 25 mass/damping pairs", seen.len());
    let masses: std::collections::BTreeSet<i64> = seen.iter().map(|s| s.0).collect();
    assert_eq!(masses.into_iter().collect::<Vec<_>>(), [75, 85, 100, 115, 125]);
}

#[test]
fn ratio_one_after_a_perturbed_episode_is_bit_identical_to_nominal() {
    let nominal = nominal_model(Task::Walker2d);
    let spec = PerturbationSpec {
        mass: Ratio::Choice(vec![1.25, 1.0]),
        damping: Ratio::Choice(vec![0.75, 1.0]),
        friction: Ratio::Choice(vec![0.6, 1.0]),
        foot: 1.0,
        scale_inertia: true,
    };
    let mut e = env_with(Task::Walker2d, spec, 1);
    let (mut perturbed, mut restored) = (false, false);
    for _ in 0..100 {
        e.reset();
        let p = e.perturbation();
        let m = e.sim().model();
        if p.mass != 1.0 && p.damping != 1.0 && p.friction != 1.0 {
            perturbed = true;
            assert_eq!(
                m.body_inertia(),
                &scaled(nominal.body_inertia(), p.mass)[..],
                "inertia scales with mass when switched on"
            );
        }
        if perturbed && p.mass == 1.0 && p.damping == 1.0 && p.friction == 1.0 {
            restored = true;
            assert_eq!(m.body_mass(), nominal.body_mass());
            assert_eq!(m.body_inertia(), nominal.body_inertia());
            assert_eq!(m.dof_damping(), nominal.dof_damping());
            assert_eq!(m.geom_friction(), nominal.geom_friction());
        }
    }
    assert!(perturbed && restored, "should see a perturbed episode followed by a nominal one");
}

#[test]
fn pendulum_training_draws_only_mass_from_its_set() {
    let nominal = nominal_model(Task::InvertedPendulum);
    let mut e = env_with(Task::InvertedPendulum, PerturbationSpec::training(Task::InvertedPendulum), 2);
    let mut masses = std::collections::BTreeSet::new();
    for _ in 0..200 {
        e.reset();
        let p = e.perturbation();
        assert_eq!(p.damping, 1.0);
        assert_eq!(e.sim().model().body_mass(), &scaled(nominal.body_mass(), p.mass)[..]);
        assert_eq!(e.sim().model().dof_damping(), nominal.dof_damping());
        masses.insert((p.mass * 100.0).round() as i64);
    }
    assert_eq!(masses.into_iter().collect::<Vec<_>>(), [25, 50, 75, 100, 150, 200, 300, 500]);
}

#[test]
fn fixed_friction_scales_only_sliding_friction() {
    let nominal = nominal_model(Task::Hopper);
    let spec = PerturbationSpec::parse("friction=0.8", Task::Hopper).unwrap();
    let e = env_with(Task::Hopper, spec, 0);
    let got = e.sim().model().geom_friction();
    for (g, (f, n)) in got.chunks(3).zip(nominal.geom_friction().chunks(3)).enumerate() {
        assert_eq!(f, [n[0] * 0.8, n[1], n[2]], "geom {g}");
    }
    assert_eq!(e.perturbation(), Perturbation { friction: 0.8, ..Perturbation::NOMINAL });
}

#[test]
fn fixed_mass_and_damping_parse_and_apply() {
    let nominal = nominal_model(Task::HalfCheetah);
    let spec = PerturbationSpec::parse("mass=1.25,damping=0.75", Task::HalfCheetah).unwrap();
    let mut e = env_with(Task::HalfCheetah, spec, 0);
    for _ in 0..3 {
        e.reset();
        assert_eq!(e.sim().model().body_mass(), &scaled(nominal.body_mass(), 1.25)[..]);
        assert_eq!(e.sim().model().dof_damping(), &scaled(nominal.dof_damping(), 0.75)[..]);
    }
}

#[test]
fn episode_summary_reports_its_perturbation() {
    let mut e = env_with(Task::Hopper, PerturbationSpec::training(Task::Hopper), 3);
    for _ in 0..5 {
        e.reset();
        let p = e.perturbation();
        while !e.is_done() {
            e.step(&[0.0; 3]).unwrap();
        }
        assert_eq!(e.episode_summary().perturbation, p);
    }
}

#[test]
fn mass_perturbation_changes_the_dynamics() {
    let run = |spec: PerturbationSpec| {
        let mut e = env_with(Task::Hopper, spec, 9);
        for _ in 0..10 {
            e.step(&[0.5, -0.5, 0.5]).unwrap();
        }
        e.qpos().to_vec()
    };
    let nominal = run(PerturbationSpec::nominal());
    assert_eq!(nominal, run(PerturbationSpec::nominal()), "deterministic");
    let heavy = run(PerturbationSpec::parse("mass=1.25", Task::Hopper).unwrap());
    let damped = run(PerturbationSpec::parse("damping=0.75", Task::Hopper).unwrap());
    assert!(nominal.iter().zip(&heavy).any(|(a, b)| (a - b).abs() > 1e-4), "{nominal:?} vs {heavy:?}");
    assert!(nominal.iter().zip(&damped).any(|(a, b)| (a - b).abs() > 1e-6), "{nominal:?} vs {damped:?}");
}

#[test]
fn foot_length_rebuilds_the_capsule_about_its_centre() {
    let nominal = nominal_model(Task::Hopper);
    let e = env_with(Task::Hopper, PerturbationSpec::parse("foot=1.2", Task::Hopper).unwrap(), 0);
    let m = e.sim().model();
    let foot = (0..m.ngeom()).find(|&g| m.geom_name(g) == "foot_geom").unwrap();
    let size = &m.geom_size()[3 * foot..3 * foot + 2];
    assert_close("foot radius, half-length", size, &[0.06, 0.195 * 1.2], 1e-12);
    // same centre in the foot body frame (which itself stays put under coordinate="global")
    assert_close(
        "foot centre",
        &m.geom_pos()[3 * foot..3 * foot + 3],
        &nominal.geom_pos()[3 * foot..3 * foot + 3],
        1e-12,
    );
    // mass from density 1000: a longer capsule, same end caps
    let r: f64 = 0.06;
    let vol = |half: f64| std::f64::consts::PI * r * r * 2.0 * half + 4.0 / 3.0 * std::f64::consts::PI * r.powi(3);
    let foot_body = m.nbody() - 1;
    assert!((m.body_mass()[foot_body] - 1000.0 * vol(0.195 * 1.2)).abs() < 1e-9);
    assert!((nominal.body_mass()[foot_body] - 1000.0 * vol(0.195)).abs() < 1e-9);
    // the rest of the robot is unchanged
    assert_eq!(m.body_mass()[..foot_body], nominal.body_mass()[..foot_body]);
    // the perturbation is reported
    assert_eq!(e.perturbation().foot, 1.2);
    // and the nominal values perturbations start from are the rebuilt model's
    assert_eq!(e.nominal().body_mass, m.body_mass());
}

#[test]
fn foot_length_changes_the_dynamics() {
    let run = |foot: &str| {
        let mut e = env_with(Task::Hopper, PerturbationSpec::parse(foot, Task::Hopper).unwrap(), 4);
        let mut rewards = Vec::new();
        for _ in 0..60 {
            let s = e.step(&[0.3, -0.6, 0.9]).unwrap();
            rewards.push(s.reward);
            if s.terminated {
                break;
            }
        }
        (e.qpos().to_vec(), rewards)
    };
    let (q1, r1) = run("foot=1");
    let (q2, r2) = run("foot=0.75");
    assert_eq!(run("foot=1").0, q1);
    assert!(q1.iter().zip(&q2).any(|(a, b)| (a - b).abs() > 1e-3), "{q1:?} vs {q2:?}");
    assert_ne!(r1, r2);
}

#[test]
fn walker_foot_scales_both_feet() {
    let e = env_with(Task::Walker2d, PerturbationSpec::parse("foot=0.8", Task::Walker2d).unwrap(), 0);
    let m = e.sim().model();
    for name in ["foot_geom", "foot_left_geom"] {
        let g = (0..m.ngeom()).find(|&g| m.geom_name(g) == name).unwrap();
        assert_close(name, &m.geom_size()[3 * g + 1..3 * g + 2], &[0.1 * 0.8], 1e-12);
    }
}
