//! The log files' schemas (progress.csv, metrics.jsonl, eval.csv, meta.json) and TensorBoard event
//! files read back by the Python `tensorboard` package's EventAccumulator.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

use relce_gpu::run::tensorboard::EventWriter;

use super::{assert_exit, event_file, python_with_tensorboard, run_toy, scratch, stderr, toy_config};

/// The schema users' scripts rely on; changing it is a breaking change.
const PROGRESS_HEADER: &str = "step,epoch,wall_time,losses/toy,charts/toy_score,perf/steps_per_sec";
const EVAL_HEADER: &str = "step,episode,return,length,normalized,mass_ratio,damping_ratio,seed";

fn csv(path: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header = lines.next().unwrap().split(',').map(str::to_string).collect();
    (header, lines.map(|l| l.split(',').map(str::to_string).collect()).collect())
}

#[test]
fn progress_metrics_and_eval_schemas_are_stable() {
    let root = scratch("log-schema");
    let cfg = toy_config(&root, "");
    let dir = root.join("run");
    assert_exit(&run_toy(&cfg, &dir, &[]), 0);

    let (header, rows) = csv(&dir.join("progress.csv"));
    assert_eq!(header.join(","), PROGRESS_HEADER);
    let steps: Vec<u64> = rows.iter().map(|r| r[0].parse().unwrap()).collect();
    assert_eq!(
        steps,
        (1..=24).map(|i| i * 5).collect::<Vec<u64>>(),
        "one row per log step (log_interval 5, 120 steps)"
    );
    for r in &rows {
        assert_eq!(r.len(), header.len(), "row {r:?}");
        let step: u64 = r[0].parse().unwrap();
        assert_eq!(r[1], "", "the toy job has no epochs");
        assert!(r[3].parse::<f64>().unwrap() >= 0.0);
        assert_eq!(r[4].is_empty(), !step.is_multiple_of(30), "toy_score only at evaluation steps: {r:?}");
        assert_eq!(r[5], "1000", "the fixed test clock makes steps/s 1000");
    }

    let jsonl = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
    let objects: Vec<serde_json::Map<String, serde_json::Value>> =
        jsonl.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(objects.len(), rows.len());
    for (o, r) in objects.iter().zip(&rows) {
        let mut keys: Vec<&str> = o.keys().map(String::as_str).collect();
        let mut want: Vec<&str> = header.iter().map(String::as_str).collect();
        keys.sort();
        want.sort();
        assert_eq!(keys, want, "every line has every column");
        assert_eq!(o["step"].as_u64().unwrap().to_string(), r[0]);
        assert_eq!(o["losses/toy"].as_f64().unwrap(), r[3].parse::<f64>().unwrap(), "same value in both logs");
        assert_eq!(o["charts/toy_score"].is_null(), r[4].is_empty());
    }

    let (header, rows) = csv(&dir.join("eval.csv"));
    assert_eq!(header.join(","), EVAL_HEADER);
    assert_eq!(rows.len(), 4 * 2, "4 evaluations × 2 episodes");
    for (i, r) in rows.iter().enumerate() {
        assert_eq!(r[0], ((i / 2 + 1) * 30).to_string());
        assert_eq!(r[1], (i % 2).to_string());
        assert_eq!(r[7], (7 + i % 2).to_string(), "episode seed");
    }

    let meta: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("meta.json")).unwrap()).unwrap();
    for key in ["relce_gpu_version", "git_commit", "task", "algo", "seed", "system", "started", "resumes"] {
        assert!(meta.get(key).is_some(), "meta.json lacks `{key}`: {meta}");
    }
    assert_eq!(meta["seed"], 7);
    for key in ["backend", "adapter", "driver", "mujoco_version", "seeds"] {
        assert!(meta["system"].get(key).is_some(), "meta.json system lacks `{key}`");
    }
    for key in ["time", "host", "pid", "step", "argv", "slurm"] {
        assert!(meta["started"].get(key).is_some(), "meta.json started lacks `{key}`");
    }
}

/// Reads every scalar of the event files in `dir` with TensorBoard's EventAccumulator:
/// tag → [(step, value, wall_time)].
fn read_with_tensorboard(dir: &Path) -> BTreeMap<String, Vec<(i64, f64, f64)>> {
    let python = python_with_tensorboard();
    let script = r#"
import json, sys
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
ea = EventAccumulator(sys.argv[1], size_guidance={"scalars": 0})
ea.Reload()
print(json.dumps({t: [[e.step, e.value, e.wall_time] for e in ea.Scalars(t)] for t in ea.Tags()["scalars"]}))
"#;
    let out = Command::new(python).args(["-c", script]).arg(dir).output().unwrap();
    assert!(out.status.success(), "EventAccumulator failed: {}", String::from_utf8_lossy(&out.stderr));
    let parsed: BTreeMap<String, Vec<(i64, f64, f64)>> = serde_json::from_slice(&out.stdout).unwrap();
    parsed
}

#[test]
fn tensorboard_reads_back_the_event_writer() {
    let dir = scratch("tb-writer");
    let mut w = EventWriter::create(&dir, 1_700_000_000.0, "testhost").unwrap();
    w.scalars(1, 1_700_000_001.5, &[("losses/critic", 0.25), ("charts/episodic_return", -3.5)]).unwrap();
    w.scalars(300, 1_700_000_002.0, &[("losses/critic", 1e-7)]).unwrap();
    w.scalars(1 << 40, 1_700_000_003.0, &[("losses/critic", f32::MAX)]).unwrap();
    drop(w);
    let got = read_with_tensorboard(&dir);
    assert_eq!(got.keys().collect::<Vec<_>>(), ["charts/episodic_return", "losses/critic"]);
    let critic: Vec<(i64, f32)> = got["losses/critic"].iter().map(|(s, v, _)| (*s, *v as f32)).collect();
    assert_eq!(critic, [(1, 0.25), (300, 1e-7), (1 << 40, f32::MAX)]);
    assert_eq!(got["charts/episodic_return"][0].0, 1);
    assert_eq!(got["charts/episodic_return"][0].1, -3.5);
    assert!((got["losses/critic"][1].2 - 1_700_000_002.0).abs() < 1e-6, "wall time");
}

#[test]
fn tensorboard_reads_back_a_run_with_the_csv_values() {
    let root = scratch("tb-run");
    let cfg = toy_config(&root, "");
    let dir = root.join("run");
    assert_exit(&run_toy(&cfg, &dir, &[]), 0);
    let name = event_file(&dir).file_name().unwrap().to_string_lossy().into_owned();
    assert!(name.starts_with("events.out.tfevents."), "{name}");
    let got = read_with_tensorboard(&dir);
    let (header, rows) = csv(&dir.join("progress.csv"));
    for (col, tag) in header.iter().enumerate().skip(3) {
        let want: Vec<(i64, f32)> = rows
            .iter()
            .filter(|r| !r[col].is_empty())
            .map(|r| (r[0].parse().unwrap(), r[col].parse::<f64>().unwrap() as f32))
            .collect();
        let have: Vec<(i64, f32)> = got[tag.as_str()].iter().map(|(s, v, _)| (*s, *v as f32)).collect();
        assert_eq!(have, want, "tag {tag}");
    }
    assert_eq!(got.len(), header.len() - 3, "no other tags: {:?}", got.keys());
}

/// Reads the text summaries of the event files in `dir` with TensorBoard's EventAccumulator:
/// tag → (plugin name, the texts in step order).
fn read_texts_with_tensorboard(dir: &Path) -> BTreeMap<String, (String, Vec<String>)> {
    let python = python_with_tensorboard();
    let script = r#"
import json, sys
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
ea = EventAccumulator(sys.argv[1], size_guidance={"tensors": 0})
ea.Reload()
print(json.dumps({t: [ea.SummaryMetadata(t).plugin_data.plugin_name,
                      [v.decode() for e in ea.Tensors(t) for v in e.tensor_proto.string_val]]
                  for t in ea.Tags()["tensors"]}))
"#;
    let out = Command::new(python).args(["-c", script]).arg(dir).output().unwrap();
    assert!(out.status.success(), "EventAccumulator failed: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn tensorboard_reads_back_a_text_summary() {
    let dir = scratch("tb-text");
    let mut w = EventWriter::create(&dir, 1_700_000_000.0, "testhost").unwrap();
    w.text(0, 1_700_000_000.5, "notes", "|a|b|\n|-|-|\n|x|ünï|\n").unwrap();
    drop(w);
    let got = read_texts_with_tensorboard(&dir);
    assert_eq!(got.len(), 1, "{got:?}");
    assert_eq!(got["notes/text_summary"], ("text".to_string(), vec!["|a|b|\n|-|-|\n|x|ünï|\n".to_string()]));
}

#[test]
fn a_run_logs_its_resolved_hyperparameters_as_tensorboard_text() {
    let root = scratch("tb-hparams");
    let cfg = toy_config(&root, "");
    let dir = root.join("run");
    let out = run_toy(&cfg, &dir, &["--set", "toy.lr=0.125"]);
    assert_exit(&out, 0);
    let device: Vec<String> = stderr(&out).lines().filter(|l| l.starts_with("device: ")).map(str::to_string).collect();
    assert_eq!(device, ["device: host (none (toy job))"], "the toy job's device line");
    let got = read_texts_with_tensorboard(&dir);
    let (plugin, texts) = &got["hyperparameters/text_summary"];
    assert_eq!(plugin, "text");
    assert_eq!(texts.len(), 1, "written once, at the start: {texts:?}");
    let table = &texts[0];
    assert!(table.starts_with("|param|value|\n|-|-|\n"), "{table}");
    for row in ["|run.seed|7|", "|run.task|\"toy\"|", "|toy.lr|0.125|", "|toy.steps|120|"] {
        assert!(table.lines().any(|l| l == row), "no row `{row}` in\n{table}");
    }
    let run_dir = format!("|run.run_dir|\"{}\"|", dir.display());
    assert!(table.lines().any(|l| l == run_dir), "the resolved run directory: {table}");
}
