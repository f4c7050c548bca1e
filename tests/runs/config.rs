//! Config errors carry file, line, key and what was expected; overrides apply in order; the CLI's
//! `config check|print` and every shipped config.

use relce_gpu::Error;
use relce_gpu::algo::collect::CollectConfig;
use relce_gpu::algo::combo::offline::OfflineConfig;
use relce_gpu::algo::relce::RelceConfig;
use relce_gpu::cli::run::OverrideArgs;
use relce_gpu::run::config::{ConfigSource, resolve};
use relce_gpu::run::{DeviceChoice, RunConfig};
use relce_gpu::toy::ToyConfig;

use super::{assert_exit, bin, scratch, stderr};

const GOOD: &str = "[run]\ntask = \"toy\"\nalgo = \"toy\"\nseed = 1\n\n[toy]\nlr = 0.2\n";

fn resolve_text(text: &str, set: &[&str]) -> relce_gpu::Result<ToyConfig> {
    let mut src = ConfigSource::from_text("configs/x.toml", text);
    let args = OverrideArgs { set: set.iter().map(|s| s.to_string()).collect(), ..OverrideArgs::default() };
    src.overrides = args.overrides()?;
    resolve(&src)
}

/// The (line, key, detail) of a config error; panics on any other outcome.
fn config_error(result: relce_gpu::Result<ToyConfig>) -> (Option<usize>, String, String) {
    match result {
        Err(Error::Config { file, line, key, detail }) => {
            assert_eq!(file.to_string_lossy(), "configs/x.toml");
            (line, key, detail)
        }
        other => panic!("expected a config error, got {other:?}"),
    }
}

#[test]
fn unknown_key_names_line_key_and_suggests_the_right_name() {
    let text = "[run]\ntask = \"toy\"\nalgo = \"toy\"\nkeep_lst = 3\n";
    let (line, key, detail) = config_error(resolve_text(text, &[]));
    assert_eq!(line, Some(4));
    assert_eq!(key, "run.keep_lst");
    assert!(detail.contains("unknown field `keep_lst`"), "{detail}");
    assert!(detail.contains("did you mean `keep_last`?"), "{detail}");
}

#[test]
fn unknown_section_suggests_the_right_name() {
    let text = "[run]\ntask = \"toy\"\nalgo = \"toy\"\n\n[tyo]\nlr = 1.0\n";
    let (line, key, detail) = config_error(resolve_text(text, &[]));
    assert_eq!((line, key.as_str()), (Some(5), "tyo"));
    assert!(detail.contains("did you mean `toy`?"), "{detail}");
}

#[test]
fn wrong_type_names_line_key_and_expected_type() {
    let text = "[run]\ntask = \"toy\"\nalgo = \"toy\"\n\n[toy]\nsteps = \"many\"\n";
    let (line, key, detail) = config_error(resolve_text(text, &[]));
    assert_eq!((line, key.as_str()), (Some(6), "toy.steps"));
    assert!(detail.contains("invalid type: string \"many\", expected u64"), "{detail}");
}

#[test]
fn out_of_range_names_line_key_and_range() {
    let text = "[run]\ntask = \"toy\"\nalgo = \"toy\"\n\n[toy]\ndim = 4\nlr = 0.0\n";
    let (line, key, detail) = config_error(resolve_text(text, &[]));
    assert_eq!((line, key.as_str()), (Some(7), "toy.lr"));
    assert!(detail.contains("expected a value in (0, 100], got 0"), "{detail}");
}

#[test]
fn every_broken_rule_is_reported_in_line_order() {
    let text = "[run]\ntask = \"toy\"\nalgo = \"toy\"\nkeep_last = 0\n\n[toy]\nlr = 500.0\n";
    let err = resolve_text(text, &[]).unwrap_err().to_string();
    let (a, b) = (err.find("run.keep_last").expect(&err), err.find("toy.lr").expect(&err));
    assert!(a < b, "{err}");
    assert!(err.contains("configs/x.toml:4:") && err.contains("configs/x.toml:7:"), "{err}");
}

#[test]
fn missing_required_key_is_named() {
    let (line, key, detail) = config_error(resolve_text("[run]\nalgo = \"toy\"\n", &[]));
    assert_eq!((line, key.as_str()), (Some(1), "run.task"));
    assert!(detail.contains("missing field `task`"), "{detail}");
}

#[test]
fn overrides_apply_over_the_file_and_later_ones_win() {
    let mut src = ConfigSource::from_text("configs/x.toml", GOOD);
    let args = OverrideArgs {
        set: vec!["toy.lr=0.5".into(), "toy.steps=9".into(), "toy.lr=0.25".into(), "run.seed=4".into()],
        seed: Some(11),
        seeds: None,
        device: Some(DeviceChoice::Cpu),
        run_dir: Some("somewhere/else".into()),
    };
    src.overrides = args.overrides().unwrap();
    let c: ToyConfig = resolve(&src).unwrap();
    assert_eq!(c.toy.lr, 0.25);
    assert_eq!(c.toy.steps, 9);
    assert_eq!(c.run.seed, 11, "--seed applies after --set");
    assert_eq!(c.run.device, DeviceChoice::Cpu);
    assert_eq!(c.run.run_dir.to_string_lossy(), "somewhere/else");
    assert_eq!(c.toy.dim, 8, "untouched keys keep their defaults");
    // A bare word is a string: `--set run.device=software`.
    let c = resolve_text(GOOD, &["run.device=software", "run.task=other-task"]).unwrap();
    assert_eq!((c.run.device, c.run.task.as_str()), (DeviceChoice::Software, "other-task"));
}

#[test]
fn bad_override_names_the_flag() {
    let (line, key, detail) = config_error(resolve_text(GOOD, &["toy.steps=abc"]));
    assert_eq!((line, key.as_str()), (None, "toy.steps"));
    assert!(detail.contains("expected u64") && detail.contains("--set toy.steps=abc"), "{detail}");
    let (_, key, detail) = config_error(resolve_text(GOOD, &["toy.lrr=1"]));
    assert_eq!(key, "toy.lrr");
    assert!(detail.contains("did you mean `lr`?") && detail.contains("--set toy.lrr=1"), "{detail}");
    let (_, key, detail) = config_error(resolve_text(GOOD, &["run.keep_last=0"]));
    assert_eq!(key, "run.keep_last");
    assert!(detail.contains("--set run.keep_last=0"), "{detail}");
    let (_, key, detail) = config_error(resolve_text(GOOD, &["run.task.x=1"]));
    assert_eq!(key, "run.task.x");
    assert!(detail.contains("not a section"), "{detail}");
    assert!(matches!(resolve_text(GOOD, &["novalue"]), Err(Error::Input(_))));
}

#[test]
fn cli_config_check_reports_file_line_key_and_exits_2() {
    let dir = scratch("config-cli");
    let path = dir.join("bad.toml");
    std::fs::write(&path, "[run]\ntask = \"toy\"\nalgo = \"toy\"\nseed = -3\n").unwrap();
    let out = bin().args(["config", "check"]).arg(&path).output().unwrap();
    assert_exit(&out, 2);
    let err = stderr(&out);
    assert!(err.contains(&format!("{}:4: `run.seed`", path.display())), "{err}");
    assert!(err.contains("expected u64"), "{err}");

    std::fs::write(&path, "[run]\ntask = \"toy\"\nalgo = \"tyo\"\n").unwrap();
    let out = bin().args(["config", "check"]).arg(&path).output().unwrap();
    assert_exit(&out, 2);
    assert!(
        stderr(&out).contains(":3: `run.algo`: unknown algorithm `tyo`")
            && stderr(&out).contains("did you mean `toy`?"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn malformed_input_never_panics() {
    let dir = scratch("config-malformed");
    let cases: [(&str, &[&str]); 8] = [
        ("", &[]),
        ("\u{0}\u{1}garbage = = =", &[]),
        ("[run]\nalgo = 3\ntask = \"t\"\n", &[]),
        ("[run\n", &[]),
        (GOOD, &["--set", "=3"]),
        (GOOD, &["--set", "run=3"]),
        (GOOD, &["--set", "toy.dim=[1, {a = 2}]"]),
        (GOOD, &["--set", "toy.dim=99999999999999999999999"]),
    ];
    for (i, (text, extra)) in cases.iter().enumerate() {
        let path = dir.join(format!("case{i}.toml"));
        std::fs::write(&path, text).unwrap();
        let out = bin().args(["config", "check"]).arg(&path).args(*extra).output().unwrap();
        assert_exit(&out, 2);
        assert!(!stderr(&out).contains("panicked"), "case {i}: {}", stderr(&out));
    }
    let out = bin().args(["config", "check", "/nonexistent/file.toml"]).output().unwrap();
    assert_exit(&out, 2);
}

#[test]
fn cli_config_print_resolves_and_json_matches_toml() {
    let dir = scratch("config-print");
    let path = dir.join("c.toml");
    std::fs::write(&path, GOOD).unwrap();
    let toml_out =
        bin().args(["config", "print"]).arg(&path).args(["--set", "toy.dim=3", "--seed", "5"]).output().unwrap();
    assert_exit(&toml_out, 0);
    let printed: toml::Table = toml::from_str(&String::from_utf8(toml_out.stdout).unwrap()).unwrap();
    assert_eq!(printed["toy"]["dim"].as_integer(), Some(3));
    assert_eq!(printed["run"]["seed"].as_integer(), Some(5));
    assert_eq!(printed["run"]["log_interval"].as_integer(), Some(1000), "defaults are filled in");
    // The printed config reads back as the same config.
    let again = resolve_text(&toml::to_string(&printed).unwrap(), &[]).unwrap();
    assert_eq!(again, resolve_text(GOOD, &["toy.dim=3", "run.seed=5"]).unwrap());

    let json_out = bin()
        .args(["config", "print"])
        .arg(&path)
        .args(["--set", "toy.dim=3", "--seed", "5", "--format", "json"])
        .output()
        .unwrap();
    assert_exit(&json_out, 0);
    let json: serde_json::Value = serde_json::from_slice(&json_out.stdout).unwrap();
    assert_eq!(json, serde_json::to_value(&again).unwrap());
}

#[test]
fn every_shipped_config_checks() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
    let mut n = 0;
    for entry in walk(&root) {
        if entry.extension().is_some_and(|e| e == "toml") {
            let out = bin().args(["config", "check"]).arg(&entry).output().unwrap();
            assert_exit(&out, 0);
            n += 1;
        }
    }
    assert!(n >= 1, "no configs found under {}", root.display());
}

fn walk(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let p = e.path();
        if p.is_dir() { out.extend(walk(&p)) } else { out.push(p) }
    }
    out
}

const RELCE: &str = "[run]\ntask = \"hopper-medium\"\nalgo = \"relce\"\n\n[offline]\nrun_dir = \"runs/combo\"\n";
const OFFLINE: &str = "[run]\ntask = \"hopper-medium\"\nalgo = \"combo\"\n\n[dataset]\nenv = \"hopper\"\nfiles = [\"hopper-medium.hdf5\"]\n";

/// The (key, detail) of the config error `text` with `set` gives as config type `C`.
fn refusal<C: RunConfig>(text: &str, set: &[&str]) -> (String, String) {
    let mut src = ConfigSource::from_text("configs/x.toml", text);
    let args = OverrideArgs { set: set.iter().map(|s| s.to_string()).collect(), ..OverrideArgs::default() };
    src.overrides = args.overrides().unwrap();
    match resolve::<C>(&src) {
        Err(Error::Config { key, detail, .. }) => (key, detail),
        Err(other) => panic!("{set:?}: expected a config error, got {other}"),
        Ok(_) => panic!("{set:?}: expected a config error, the config resolved"),
    }
}

#[test]
fn relce_refuses_zero_warmup_episodes_and_exits_2() {
    assert!(resolve::<RelceConfig>(&ConfigSource::from_text("configs/x.toml", RELCE)).is_ok());
    let (key, detail) = refusal::<RelceConfig>(RELCE, &["online.warmup_episodes=0"]);
    assert_eq!(key, "online.warmup_episodes");
    assert!(detail.contains("expected ≥ 1 episode"), "{detail}");

    let dir = scratch("config-warmup");
    let path = dir.join("relce.toml");
    std::fs::write(&path, format!("{RELCE}\n[online]\nwarmup_episodes = 0\n")).unwrap();
    let out = bin().args(["config", "check"]).arg(&path).output().unwrap();
    assert_exit(&out, 2);
    let err = stderr(&out);
    assert!(err.contains(&format!("{}:9: `online.warmup_episodes`", path.display())), "{err}");
    assert!(err.contains("expected ≥ 1 episode") && !err.contains("panicked"), "{err}");
}

#[test]
fn zero_hidden_widths_are_refused() {
    for set in ["dynamics.hidden=[200, 0, 200, 200]", "combo.hidden=[0]"] {
        let (key, detail) = refusal::<OfflineConfig>(OFFLINE, &[set]);
        assert_eq!(key, set.split('=').next().unwrap());
        assert_eq!(detail, "expected widths ≥ 1 (from `--set ".to_string() + set + "`)");
    }
    for set in ["residual.hidden=[256, 0]", "encoder.decoder_hidden=[0, 256]"] {
        let (key, detail) = refusal::<RelceConfig>(RELCE, &[set]);
        assert_eq!(key, set.split('=').next().unwrap());
        assert!(detail.starts_with("expected widths ≥ 1"), "{detail}");
    }
    let (key, detail) = refusal::<CollectConfig>("[run]\ntask = \"hopper\"\nalgo = \"collect\"\n", &["sac.hidden=[0]"]);
    assert_eq!(key, "sac.hidden");
    assert!(detail.starts_with("expected a non-empty list of widths in 1..=8192"), "{detail}");
}

#[test]
fn zero_batches_are_refused() {
    let (key, detail) = refusal::<OfflineConfig>(OFFLINE, &["combo.batch=0"]);
    assert_eq!(key, "combo.batch");
    assert!(detail.starts_with("expected a value in [2, 65536], got 0"), "{detail}");
    let (key, detail) = refusal::<OfflineConfig>(OFFLINE, &["dynamics.batch=0"]);
    assert_eq!(key, "dynamics.batch");
    assert!(detail.starts_with("expected a value in [1, 65536], got 0"), "{detail}");
    let (key, detail) = refusal::<RelceConfig>(RELCE, &["encoder.batch=0"]);
    assert_eq!(key, "encoder.batch");
    assert!(detail.starts_with("expected a value in [1, 65536], got 0"), "{detail}");
}

#[test]
fn max_epochs_zero_means_no_bound_and_prints_as_zero() {
    let src = ConfigSource::from_text("configs/x.toml", OFFLINE);
    let c: OfflineConfig = resolve(&src).unwrap();
    assert_eq!(c.dynamics.max_epochs, None);
    assert!(relce_gpu::run::config::to_toml(&c).unwrap().contains("\nmax_epochs = 0\n"));
    let mut src = ConfigSource::from_text("configs/x.toml", OFFLINE);
    let args = OverrideArgs { set: vec!["dynamics.max_epochs=3".into()], ..OverrideArgs::default() };
    src.overrides = args.overrides().unwrap();
    let c: OfflineConfig = resolve(&src).unwrap();
    assert_eq!(c.dynamics.max_epochs, Some(3));
}

#[test]
fn non_finite_and_out_of_f32_range_numbers_are_refused_in_every_section() {
    // `inf` passed `combo.cql_weight ≥ 0` and diverged at step 5; 1e39 reads as inf in an f32 field.
    for set in ["combo.cql_weight=inf", "combo.tau=nan", "dynamics.weight_decays=[1e-4, 1e-4, -inf, 1e-4, 1e-4]"] {
        let (key, detail) = refusal::<OfflineConfig>(OFFLINE, &[set]);
        assert_eq!(key, set.split('=').next().unwrap());
        assert!(detail.starts_with("expected a finite number (|x| ≤ 3.4e38), got `"), "{detail}");
    }
    let (key, detail) = refusal::<RelceConfig>(RELCE, &["encoder.lr=1e39"]);
    assert_eq!((key.as_str(), detail.contains("got `1e39`")), ("encoder.lr", true), "{detail}");
    let (line, key, detail) =
        config_error(resolve_text("[run]\ntask = \"toy\"\nalgo = \"toy\"\n[toy]\nlr = +inf\n", &[]));
    assert_eq!((line, key.as_str()), (Some(5), "toy.lr"), "the file's line is named");
    assert!(detail.contains("got `+inf`"), "{detail}");
    assert!(
        resolve::<OfflineConfig>(&ConfigSource::from_text("x.toml", OFFLINE)).is_ok(),
        "finite values still resolve"
    );
}

#[test]
fn an_override_that_changes_a_sections_shape_names_it_and_the_type_held() {
    // `--set run=3` used to drop the whole [run] section ("run.algo missing").
    let (line, key, detail) = config_error(resolve_text(GOOD, &["run=3"]));
    assert_eq!((line, key.as_str()), (None, "run"));
    assert!(
        detail.contains("a section") && detail.contains("an integer") && detail.contains("--set run=3"),
        "{detail}"
    );
    assert!(detail.contains("`run.KEY=VALUE`"), "{detail}");
    let (_, key, detail) = config_error(resolve_text(GOOD, &["run.seed.x=1"]));
    assert_eq!(key, "run.seed.x");
    assert!(
        detail.contains("`run.seed` holds an integer, not a section") && detail.contains("--set run.seed.x=1"),
        "{detail}"
    );
    let (_, _, detail) = config_error(resolve_text(GOOD, &["toy.lr={a = 1}"]));
    assert!(detail.contains("`toy.lr` holds a float, not a section"), "{detail}");
    // A section replaced by a whole inline table is a value of the same shape.
    assert_eq!(resolve_text(GOOD, &["toy={steps = 3}"]).unwrap().toy.steps, 3);
    let dir = scratch("set-shape");
    let out =
        bin().args(["config", "check"]).arg(super::toy_config(&dir, "")).args(["--set", "run=3"]).output().unwrap();
    assert_exit(&out, 2);
    assert!(stderr(&out).contains("a section"), "{}", stderr(&out));
}

#[test]
fn a_job_given_another_jobs_config_names_the_command_it_is_for() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
    // One shipped config of each job kind, with the command that runs it.
    let kinds = [
        ("collect", root.join("collect/hopper.toml")),
        ("offline", root.join("offline/hopper-medium.toml")),
        ("train", root.join("hopper-medium.toml")),
        ("toy", root.join("toy.toml")),
    ];
    let dir = scratch("wrong-kind");
    for (command, _) in kinds.iter().chain([("relce", root.join("toy.toml"))].iter()) {
        for (owner, file) in &kinds {
            if owner == command {
                continue;
            }
            let mut cmd = bin();
            cmd.arg(command).arg("--config").arg(file).args(["--run-dir"]).arg(dir.join("never"));
            let out = cmd.output().unwrap();
            assert_exit(&out, 2);
            let err = stderr(&out);
            let want = format!("run `relce-gpu {owner} --config {}`", file.display());
            assert!(err.contains("run.algo") && err.contains(&want), "{command} with {owner}'s config: {err}");
            assert!(!err.contains("unknown field"), "{err}");
        }
    }
    assert!(!dir.join("never").exists(), "a refused job must not create its run directory");
}
