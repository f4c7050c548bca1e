//! The `env info`, `rollout` and `bench env` commands, run as the real binary: output formats, exit code 2
//! on bad input with the error's reason on stderr.

use std::path::PathBuf;
use std::process::{Command, Output};

use serde_json::Value;

fn relce(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_relce-gpu")).args(args).output().expect("should run relce-gpu")
}

fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("relce-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn read_json(path: &PathBuf) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
}

#[test]
fn env_info_reports_the_compiled_model() {
    let out = relce(&["env", "info", "--task", "hopper"]);
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    for needle in ["observation dim    11", "frame skip         4", "RK4", "torso 3.6652", "foot_geom (2,", "2.2.2"] {
        assert!(text.contains(needle), "missing `{needle}` in:\n{text}");
    }
    let out = relce(&["env", "info", "--task", "invertedpendulum", "--json"]);
    let info: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(info["ctrlrange"], serde_json::json!([[-3.0, 3.0]]));
    assert_eq!(info["frame_skip"], 2);
    assert_eq!(info["integrator"], "RK4");
    assert_eq!(info["mujoco_version"], "2.2.2");
}

#[test]
fn rollout_with_an_actions_file_writes_the_documented_json() {
    let csv = temp("actions.csv");
    std::fs::write(&csv, "# thigh, leg, foot\n0.1,0.2,0.3\n1.5,-0.2,0\n\n0,0,0\n").unwrap();
    let out_path = temp("traj.json");
    let out = relce(&[
        "rollout",
        "--task",
        "hopper",
        "--seed",
        "3",
        "--actions",
        csv.to_str().unwrap(),
        "--out",
        out_path.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let t = read_json(&out_path);
    let keys: Vec<&String> = t.as_object().unwrap().keys().collect();
    let mut want = ["task", "mujoco_version", "seed", "perturbation", "qpos0", "qvel0", "obs0", "steps"];
    want.sort();
    let mut got = keys.clone();
    got.sort();
    assert_eq!(got, want);
    assert_eq!(t["task"], "hopper");
    assert_eq!(t["seed"], 3);
    assert_eq!(t["perturbation"]["mass"], 1.0);
    let (qpos0, qvel0, obs0) = (floats(&t["qpos0"]), floats(&t["qvel0"]), floats(&t["obs0"]));
    assert_eq!(obs0[..5], qpos0[1..]);
    assert_eq!(obs0[5..], qvel0[..]);
    let steps = t["steps"].as_array().unwrap();
    assert_eq!(steps.len(), 3, "one step per CSV row");
    assert_eq!(floats(&steps[1]["action"]), [1.5, -0.2, 0.0], "the action as the agent gave it");
    for s in steps {
        let (obs, qpos, qvel) = (floats(&s["obs"]), floats(&s["qpos"]), floats(&s["qvel"]));
        assert_eq!(obs[..5], qpos[1..], "qpos after the step");
        assert_eq!(obs[5..], qvel.iter().map(|v| v.clamp(-10.0, 10.0)).collect::<Vec<_>>()[..]);
        assert!(s["reward"].is_f64() && s["terminated"].is_boolean() && s["truncated"].is_boolean());
    }
}

#[test]
fn rollout_is_reproducible_and_reports_its_perturbation() {
    let run = |seed: &str, perturb: &str, name: &str| {
        let path = temp(name);
        let out = relce(&[
            "rollout",
            "--task",
            "walker2d",
            "--seed",
            seed,
            "--perturb",
            perturb,
            "--policy",
            "random",
            "--steps",
            "40",
            "--out",
            path.to_str().unwrap(),
        ]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        read_json(&path)
    };
    let a = run("5", "mass=1.25,damping=0.75", "a.json");
    let b = run("5", "mass=1.25,damping=0.75", "b.json");
    let c = run("6", "mass=1.25,damping=0.75", "c.json");
    assert_eq!(a, b);
    assert_ne!(a["steps"], c["steps"]);
    assert_eq!(a["perturbation"]["mass"], 1.25);
    assert_eq!(a["perturbation"]["damping"], 0.75);
    assert_eq!(a["perturbation"]["friction"], 1.0);
    assert!(a["steps"].as_array().unwrap().len() <= 40);
    let foot = run("5", "foot=1.2", "d.json");
    assert_eq!(foot["perturbation"]["foot"], 1.2);
}

#[test]
fn rollout_errors_exit_with_code_2_and_say_why() {
    let out_path = temp("never.json");
    let out = out_path.to_str().unwrap();
    let csv = temp("nan.csv");
    std::fs::write(&csv, "0,0,0\n0,0,0\n0,NaN,0\n").unwrap();
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (vec!["rollout", "--task", "hoper", "--out", out], "unknown task"),
        (
            vec!["rollout", "--task", "hopper", "--actions", csv.to_str().unwrap(), "--out", out],
            "NaN at episode step 3",
        ),
        (
            vec!["rollout", "--task", "halfcheetah", "--perturb", "foot=1.2", "--out", out],
            "only for hopper and walker2d",
        ),
        (vec!["rollout", "--task", "hopper", "--models-dir", "/nonexistent", "--out", out], "not found"),
        (
            vec!["rollout", "--task", "hopper", "--actions", "/nonexistent.csv", "--out", out],
            "cannot read actions file",
        ),
    ];
    for (args, needle) in cases {
        let o = relce(&args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(needle), "{args:?}: `{needle}` not in {err}");
    }
    let bad_dim = temp("dim.csv");
    std::fs::write(&bad_dim, "0,0\n").unwrap();
    let o = relce(&["rollout", "--task", "hopper", "--actions", bad_dim.to_str().unwrap(), "--out", out]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("2 components, expected 3"));
}

#[test]
fn bench_env_prints_a_json_record() {
    let out = relce(&[
        "bench",
        "env",
        "--task",
        "invertedpendulum",
        "--envs",
        "2",
        "--steps",
        "50",
        "--repeat",
        "1",
        "--json",
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let r: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["task"], "invertedpendulum");
    assert_eq!(r["envs"], 2);
    for key in
        ["bare_env_steps_per_s", "single_env_steps_per_s", "vec_env_steps_per_s", "single_vs_bare", "vec_speedup"]
    {
        assert!(r[key].as_f64().is_some_and(|v| v > 0.0), "{key}: {}", r[key]);
    }
}

/// A copy of the shipped models with `hopper.xml`'s `<option>` attribute `attr` set to `value`.
fn models_with(attr: &str, value: &str) -> PathBuf {
    let dir = temp(&format!("models-{attr}-{value}"));
    std::fs::create_dir_all(&dir).unwrap();
    let xml = std::fs::read_to_string(relce_gpu::env::model_path(relce_gpu::env::Task::Hopper, None)).unwrap();
    let option = "<option integrator=\"RK4\" timestep=\"0.002\"/>";
    assert!(xml.contains(option), "hopper.xml's <option> changed; update this test");
    let edited = match attr {
        "timestep" => format!("<option integrator=\"RK4\" timestep=\"{value}\"/>"),
        _ => format!("<option integrator=\"RK4\" timestep=\"0.002\" {attr}=\"{value}\"/>"),
    };
    std::fs::write(dir.join("hopper.xml"), xml.replace(option, &edited)).unwrap();
    dir
}

#[test]
fn a_model_with_a_broken_timestep_or_gravity_is_refused_naming_file_and_attribute() {
    // MuJoCo compiles these; before the check `env info` printed them and rollouts returned NaN.
    let out = temp("never.json");
    let out = out.to_str().unwrap();
    for (attr, value) in [("timestep", "0"), ("timestep", "nan"), ("timestep", "-0.002"), ("gravity", "0 0 nan")] {
        let dir = models_with(attr, value);
        let file = dir.join("hopper.xml").display().to_string();
        let d = dir.to_str().unwrap();
        let runs: Vec<(Vec<&str>, Option<&str>)> = vec![
            (vec!["env", "info", "--task", "hopper", "--models-dir", d], None),
            (vec!["rollout", "--task", "hopper", "--steps", "3", "--models-dir", d, "--out", out], None),
            // the foot perturbation compiles an edited copy in memory
            (
                vec![
                    "rollout",
                    "--task",
                    "hopper",
                    "--steps",
                    "3",
                    "--perturb",
                    "foot=1.2",
                    "--models-dir",
                    d,
                    "--out",
                    out,
                ],
                None,
            ),
            // jobs find models through $RELCE_MODELS_DIR
            (vec!["rollout", "--task", "hopper", "--steps", "3", "--out", out], Some(d)),
        ];
        for (args, env_dir) in runs {
            let mut cmd = Command::new(env!("CARGO_BIN_EXE_relce-gpu"));
            if let Some(d) = env_dir {
                cmd.env(relce_gpu::env::MODELS_DIR_VAR, d);
            }
            let o = cmd.args(&args).output().unwrap();
            let err = String::from_utf8_lossy(&o.stderr);
            assert_eq!(o.status.code(), Some(2), "{attr}={value} {args:?}: {err}");
            assert!(err.contains(&file) && err.contains(&format!("<option {attr}=")), "{attr}={value} {args:?}: {err}");
        }
    }
}
