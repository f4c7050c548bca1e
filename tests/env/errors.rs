//! Bad input gives clear errors, never a panic: unknown task, missing model file or directory, malformed
//! XML (with MuJoCo's message), wrong action size, impossible perturbations.

use std::path::PathBuf;

use relce_gpu::env::{Env, EnvConfig, Model, PerturbationSpec, Task, VecEnv};

use super::env;

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("relce-env-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn unknown_task_lists_the_known_ones() {
    let err = "hoper".parse::<Task>().unwrap_err().to_string();
    assert!(err.contains("hoper") && err.contains("hopper, walker2d, halfcheetah, invertedpendulum"), "{err}");
    assert_eq!("HalfCheetah".parse::<Task>().unwrap(), Task::HalfCheetah);
    assert_eq!("inverted_pendulum".parse::<Task>().unwrap(), Task::InvertedPendulum);
}

#[test]
fn missing_model_file_names_the_path() {
    let dir = temp_dir("missing");
    let config =
        EnvConfig { models_dir: Some(dir.clone()), perturbation: PerturbationSpec::nominal(), per_env: Vec::new() };
    let err = Env::new(Task::Hopper, &config, 0, 0).unwrap_err().to_string();
    assert!(err.contains(&dir.join("hopper.xml").display().to_string()) && err.contains("not found"), "{err}");
    let err = VecEnv::new(Task::Walker2d, &config, 0, 2, 2).unwrap_err().to_string();
    assert!(err.contains("walker2d.xml") && err.contains("not found"), "{err}");
    // the foot path reads the file itself
    let config = EnvConfig {
        models_dir: Some(dir.clone()),
        perturbation: PerturbationSpec::parse("foot=1.1", Task::Hopper).unwrap(),
        per_env: Vec::new(),
    };
    let err = Env::new(Task::Hopper, &config, 0, 0).unwrap_err().to_string();
    assert!(err.contains("hopper.xml") && err.contains("not found"), "{err}");
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn malformed_xml_includes_mujocos_message() {
    let dir = temp_dir("malformed");
    let path = dir.join("hopper.xml");
    std::fs::write(&path, "<mujoco model=\"broken\"><worldbody><body></worldbody></mujoco>").unwrap();
    let err = Model::from_xml_file(&path).unwrap_err().to_string();
    assert!(err.contains(&path.display().to_string()) && err.contains("MuJoCo could not load it"), "{err}");
    assert!(err.to_lowercase().contains("xml") || err.contains("line"), "should carry MuJoCo's parser text: {err}");

    std::fs::write(&path, "<mujoco><worldbody><geom type=\"capsule\" size=\"-1\" bogus=\"1\"/></worldbody></mujoco>")
        .unwrap();
    let err = Model::from_xml_file(&path).unwrap_err().to_string();
    assert!(err.contains("bogus"), "should name the unknown attribute: {err}");

    // in-memory MJCF (the foot path) reports the same way
    let err = Model::from_xml_str("<mujoco><nonsense/></mujoco>", &path).unwrap_err().to_string();
    assert!(err.contains("hopper.xml") && err.contains("nonsense"), "{err}");
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn a_model_that_does_not_fit_the_task_is_rejected() {
    let pendulum = Model::from_xml_file(&relce_gpu::env::model_path(Task::InvertedPendulum, None)).unwrap();
    let err = Env::from_model(Task::Hopper, pendulum, PerturbationSpec::nominal(), 0, 0).unwrap_err().to_string();
    assert!(err.contains("does not fit the task"), "{err}");
}

#[test]
fn wrong_action_dimension_is_an_error() {
    let mut e = env(Task::Hopper, 0);
    let err = e.step(&[0.0, 0.0]).unwrap_err().to_string();
    assert!(err.contains("hopper") && err.contains("2 components, expected 3"), "{err}");
    let config = EnvConfig::default();
    let mut v = VecEnv::new(Task::Hopper, &config, 0, 2, 1).unwrap();
    let err = v.step(&[0.0; 5]).unwrap_err().to_string();
    assert!(err.contains("5 action values for 2 environments × 3"), "{err}");
}

#[test]
fn stepping_before_reset_is_an_error() {
    let mut e = Env::new(Task::Hopper, &EnvConfig::default(), 0, 0).unwrap();
    let err = e.step(&[0.0; 3]).unwrap_err().to_string();
    assert!(err.contains("before the first reset"), "{err}");
}

#[test]
fn bad_perturbations_are_rejected() {
    for (text, task, needle) in [
        ("foot=1.2", Task::HalfCheetah, "only for hopper and walker2d"),
        ("mass=-1", Task::Hopper, "not a finite positive"),
        ("mass=abc", Task::Hopper, "not a number"),
        ("gravity=2", Task::Hopper, "expected mass, damping, friction, foot or inertia"),
        ("mass", Task::Hopper, "expected key=value"),
        ("damping=nan", Task::Walker2d, "not a finite positive"),
    ] {
        let err = PerturbationSpec::parse(text, task).unwrap_err().to_string();
        assert!(err.contains(needle), "{text}: {err}");
    }
    let empty = PerturbationSpec { mass: relce_gpu::env::Ratio::Choice(vec![]), ..PerturbationSpec::nominal() };
    let config = EnvConfig { models_dir: None, perturbation: empty, per_env: Vec::new() };
    let err = Env::new(Task::Hopper, &config, 0, 0).unwrap_err().to_string();
    assert!(err.contains("empty"), "{err}");
}

#[test]
fn zero_environments_or_threads_is_an_error() {
    let config = EnvConfig::default();
    assert!(VecEnv::new(Task::Hopper, &config, 0, 0, 1).is_err());
    assert!(VecEnv::new(Task::Hopper, &config, 0, 1, 0).is_err());
}
