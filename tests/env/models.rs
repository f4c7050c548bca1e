//! The compiled models against SPEC.md §2: body masses, dof damping, dimensions, timestep, integrator,
//! frictions, gears and control ranges.

use relce_gpu::env::{Integrator, Model, Task, model_path};

use super::assert_close;

fn load(task: Task) -> Model {
    Model::from_xml_file(&model_path(task, None)).expect("should compile the model")
}

#[test]
fn body_masses_match_spec() {
    // SPEC §2: masses as MuJoCo 2.2.2 compiles the Gym v2 MJCF (4 decimals there).
    let cases: [(Task, &[f64]); 4] = [
        (Task::Hopper, &[0.0, 3.6652, 4.0579, 2.7814, 5.3156]),
        (Task::Walker2d, &[0.0, 3.6652, 4.0579, 2.7814, 3.1667, 4.0579, 2.7814, 3.1667]),
        (Task::HalfCheetah, &[0.0, 6.2502, 1.5435, 1.5874, 1.0954, 1.4381, 1.2008, 0.8845]),
        (Task::InvertedPendulum, &[0.0, 10.4720, 5.0186]),
    ];
    for (task, want) in cases {
        assert_close(&format!("{task} body_mass"), load(task).body_mass(), want, 5.1e-5);
    }
}

#[test]
fn dof_damping_matches_spec() {
    let cases: [(Task, &[f64]); 4] = [
        (Task::Hopper, &[0.0, 0.0, 0.0, 1.0, 1.0, 1.0]),
        (Task::Walker2d, &[0.0, 0.0, 0.0, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1]),
        (Task::HalfCheetah, &[0.0, 0.0, 0.0, 6.0, 4.5, 3.0, 4.5, 3.0, 1.5]),
        (Task::InvertedPendulum, &[1.0, 1.0]),
    ];
    for (task, want) in cases {
        assert_eq!(load(task).dof_damping(), want, "{task} dof_damping");
    }
}

#[test]
fn dimensions_timestep_and_integrator_match_spec() {
    let cases = [
        (Task::Hopper, 6, 3, 0.002, Integrator::Rk4),
        (Task::Walker2d, 9, 6, 0.002, Integrator::Rk4),
        (Task::HalfCheetah, 9, 6, 0.01, Integrator::Euler),
        (Task::InvertedPendulum, 2, 1, 0.02, Integrator::Rk4),
    ];
    for (task, nq, nu, timestep, integrator) in cases {
        let m = load(task);
        assert_eq!((m.nq(), m.nv(), m.nu()), (nq, nq, nu), "{task} nq, nv, nu");
        assert_eq!(m.timestep(), timestep, "{task} timestep");
        assert_eq!(m.integrator(), integrator, "{task} integrator");
        assert_eq!(m.nu(), task.act_dim());
    }
}

#[test]
fn armature_gears_ctrlranges_and_frictions_match_spec() {
    let hopper = load(Task::Hopper);
    assert_eq!(hopper.dof_armature(), &[0.0, 0.0, 0.0, 1.0, 1.0, 1.0]);
    let gears: Vec<f64> = hopper.actuator_gear().chunks(6).map(|g| g[0]).collect();
    assert_eq!(gears, [200.0; 3]);
    assert_eq!(hopper.actuator_ctrlrange(), &[-1.0, 1.0, -1.0, 1.0, -1.0, 1.0]);
    let sliding: Vec<f64> = hopper.geom_friction().chunks(3).map(|f| f[0]).collect();
    // floor (MuJoCo default 1), torso, thigh, leg 0.9, foot 2.0
    assert_eq!(sliding, [1.0, 0.9, 0.9, 0.9, 2.0]);
    // foot capsule: radius 0.06, half-length 0.195
    assert_close("hopper foot size", &hopper.geom_size()[12..14], &[0.06, 0.195], 1e-12);

    let walker = load(Task::Walker2d);
    let sliding: Vec<f64> = walker.geom_friction().chunks(3).map(|f| f[0]).collect();
    assert_eq!(sliding, [0.7, 0.9, 0.9, 0.9, 0.9, 0.9, 0.9, 1.9]);
    assert_eq!(walker.dof_armature()[3..], [0.01; 6]);
    let gears: Vec<f64> = walker.actuator_gear().chunks(6).map(|g| g[0]).collect();
    assert_eq!(gears, [100.0; 6]);

    let cheetah = load(Task::HalfCheetah);
    let gears: Vec<f64> = cheetah.actuator_gear().chunks(6).map(|g| g[0]).collect();
    assert_eq!(gears, [120.0, 90.0, 60.0, 120.0, 60.0, 30.0]);
    assert_eq!(cheetah.dof_armature(), &[0.0, 0.0, 0.0, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1]);
    let sliding: Vec<f64> = cheetah.geom_friction().chunks(3).map(|f| f[0]).collect();
    assert_eq!(sliding, [0.4; 9]);

    let pendulum = load(Task::InvertedPendulum);
    assert_eq!(pendulum.actuator_ctrlrange(), &[-3.0, 3.0]);
    assert_eq!(pendulum.actuator_ctrllimited(), &[1]);
    assert_eq!(pendulum.actuator_gear()[0], 100.0);
    assert_close(
        "pendulum hinge range",
        &pendulum.jnt_range()[2..4],
        &[-90f64.to_radians(), 90f64.to_radians()],
        1e-12,
    );
}

#[test]
fn joint_ranges_match_spec() {
    let deg = |d: f64| d.to_radians();
    let hopper = load(Task::Hopper);
    assert_close(
        "hopper jnt_range (thigh, leg, foot)",
        &hopper.jnt_range()[6..],
        &[deg(-150.0), 0.0, deg(-150.0), 0.0, deg(-45.0), deg(45.0)],
        1e-12,
    );
    let cheetah = load(Task::HalfCheetah);
    assert_eq!(&cheetah.jnt_range()[6..], &[-0.52, 1.05, -0.785, 0.785, -0.4, 0.785, -1.0, 0.7, -1.2, 0.87, -0.5, 0.5]);
}
