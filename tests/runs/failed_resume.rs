//! A resume that fails changes nothing (issue 23, 6): log offsets in a checkpoint's state.json that
//! do not fall on a record boundary of their file, and a checkpoint whose tensors do not fit the job,
//! are refused with exit 2 before any log is cut or any newer checkpoint removed.

use std::path::Path;

use super::{assert_exit, assert_unchanged, bin, dir_contents, event_file, run_toy, scratch, stderr, toy_config};

const STEP_40: &str = "ckpt/step_0000000040";

/// A finished toy run of `dim` weights (checkpoints every 20 steps, all kept) in `root/run`.
fn finished_run(root: &Path, dim: usize) -> std::path::PathBuf {
    let cfg = toy_config(root, "");
    let text = std::fs::read_to_string(&cfg).unwrap().replace("dim = 16\n", &format!("dim = {dim}\n"));
    std::fs::write(&cfg, text).unwrap();
    let dir = root.join("run");
    assert_exit(&run_toy(&cfg, &dir, &["--set", "run.keep_last=10"]), 0);
    dir
}

fn resume_from(ckpt: &Path) -> std::process::Output {
    bin().arg("toy").arg("--resume").arg(ckpt).output().unwrap()
}

#[test]
fn log_offsets_off_a_record_boundary_are_refused_and_nothing_changes() {
    let root = scratch("failed-resume-offsets");
    let dir = finished_run(&root, 16);
    let state = dir.join(STEP_40).join("state.json");
    let original = std::fs::read_to_string(&state).unwrap();
    let json: serde_json::Value = serde_json::from_str(&original).unwrap();
    let at = |key: &str| json["logs"][key].as_u64().unwrap();
    let len = |file: &Path| std::fs::metadata(file).unwrap().len();
    let events = event_file(&dir);
    let events_name = events.file_name().unwrap().to_string_lossy().into_owned();
    // (state.json key, offset, the file the message names, what it says)
    let cases = [
        ("progress", at("progress") - 3, "progress.csv".to_string(), "in the middle of a line"),
        ("progress", len(&dir.join("progress.csv")) + 10, "progress.csv".to_string(), "past its end"),
        ("progress", 10, "progress.csv".to_string(), "inside its header"),
        ("metrics", at("metrics") - 3, "metrics.jsonl".to_string(), "in the middle of a line"),
        ("eval", at("eval") - 3, "eval.csv".to_string(), "in the middle of a line"),
        ("eval", 10, "eval.csv".to_string(), "inside its header"),
        ("events", at("events") - 5, events_name.clone(), "in the middle of a record"),
        ("events", len(&events) + 1, events_name, "past its end"),
    ];
    for (key, offset, file, what) in cases {
        let mut bad = json.clone();
        bad["logs"][key] = offset.into();
        std::fs::write(&state, serde_json::to_string_pretty(&bad).unwrap()).unwrap();
        let before = dir_contents(&dir);
        let out = resume_from(&dir.join(STEP_40));
        assert_exit(&out, 2);
        let err = stderr(&out);
        for needle in [file.as_str(), &format!("byte {offset}"), what, "--resume", "older checkpoint"] {
            assert!(err.contains(needle), "{key} = {offset}: the message lacks `{needle}`: {err}");
        }
        assert_unchanged(&dir, &before, &format!("{key} = {offset}"));
    }
    // With the recorded offsets the same checkpoint resumes.
    std::fs::write(&state, original).unwrap();
    assert_exit(&resume_from(&dir.join(STEP_40)), 0);
}

#[test]
fn a_checkpoint_whose_tensors_do_not_fit_is_refused_and_nothing_changes() {
    let root = scratch("failed-resume-tensors");
    let dir = finished_run(&root, 16);
    // The weights of a run with `toy.dim = 8` in a checkpoint of a `toy.dim = 16` run.
    let other = scratch("failed-resume-tensors-other");
    let small = finished_run(&other, 8);
    std::fs::copy(small.join(STEP_40).join("model.safetensors"), dir.join(STEP_40).join("model.safetensors")).unwrap();
    let before = dir_contents(&dir);
    let out = resume_from(&dir.join(STEP_40));
    assert_exit(&out, 2);
    assert!(stderr(&out).contains("expected [16]"), "{}", stderr(&out));
    assert_unchanged(&dir, &before, "tensors of another shape");
}
