//! `relce-gpu report` over a hand-made tree of online run directories: the table's numbers against
//! hand-computed means, standard deviations and IQMs, the probability of improvement, the notes on
//! runs without a final evaluation or without any, the HTML (parsed by python3's `html.parser` as an
//! independent reader) and LaTeX outputs, and bad input.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Output;

use crate::runs::{assert_exit, bin, scratch, stderr};

const EVAL_HEADER: &str = "step,episode,return,length,normalized,mass_ratio,damping_ratio,seed";

/// One hand-made run: its final score (4 final-evaluation episodes at score ± 1 and ± 3, so the mean
/// is `score`), or none (scored by its last evaluation in `eval.csv`, whose mean is `score`).
struct Hand {
    method: &'static str,
    task: &'static str,
    seed: u64,
    score: f64,
    final_eval: bool,
    /// The final evaluation's episodes have no normalised score: the return counts.
    returns_only: bool,
}

const fn hand(method: &'static str, task: &'static str, seed: u64, score: f64) -> Hand {
    Hand { method, task, seed, score, final_eval: true, returns_only: false }
}

const HOPPER: &str = "hopper-medium";
const PENDULUM: &str = "invertedpendulum-replay";

/// relce × adaptive-bc × hopper-medium, invertedpendulum-replay × seeds 0–2.
fn hand_runs() -> Vec<Hand> {
    vec![
        hand("relce", HOPPER, 0, 90.0),
        hand("relce", HOPPER, 1, 95.0),
        hand("relce", HOPPER, 2, 100.0),
        Hand { returns_only: true, ..hand("adaptive-bc", HOPPER, 0, 80.0) },
        hand("adaptive-bc", HOPPER, 1, 100.0),
        hand("adaptive-bc", HOPPER, 2, 102.0),
        hand("relce", PENDULUM, 0, 100.0),
        hand("relce", PENDULUM, 1, 100.0),
        hand("relce", PENDULUM, 2, 40.0),
        hand("adaptive-bc", PENDULUM, 0, 70.0),
        hand("adaptive-bc", PENDULUM, 1, 60.0),
        Hand { final_eval: false, ..hand("adaptive-bc", PENDULUM, 2, 50.0) },
    ]
}

fn config(task: &str, algo: &str, seed: u64) -> String {
    format!("[run]\ntask = \"{task}\"\nalgo = \"{algo}\"\nseed = {seed}\n")
}

/// Writes the run directories under `root`; returns them.
fn write_runs(root: &Path, runs: &[Hand]) -> Vec<PathBuf> {
    runs.iter()
        .map(|h| {
            let dir = root.join(format!("{}-{}-s{}", h.method, h.task, h.seed));
            std::fs::create_dir_all(&dir).unwrap();
            std::fs::write(dir.join("config.toml"), config(h.task, h.method, h.seed)).unwrap();
            // Step 0 (the offline policy) at 30, step 1000 at half the score, step 2000 at the score.
            let mut eval = format!("{EVAL_HEADER}\n");
            for (step, mean) in [(0, 30.0), (1000, h.score / 2.0), (2000, h.score)] {
                for (e, d) in [-1.0, 1.0].iter().enumerate() {
                    let v = mean + d;
                    eval.push_str(&format!("{step},{e},{},100,{v},1,1,7\n", v * 10.0));
                }
            }
            std::fs::write(dir.join("eval.csv"), eval).unwrap();
            if h.final_eval {
                let mut rows = format!("{EVAL_HEADER}\n");
                for (e, d) in [-1.0, 1.0, -3.0, 3.0].iter().enumerate() {
                    let v = h.score + d;
                    let normalized = if h.returns_only { String::new() } else { v.to_string() };
                    let ret = if h.returns_only { v } else { v * 10.0 };
                    rows.push_str(&format!("2000,{e},{ret},100,{normalized},1,1,7\n"));
                }
                std::fs::write(dir.join("final_eval.csv"), rows).unwrap();
            }
            dir
        })
        .collect()
}

fn report(inputs: &[PathBuf], out: &Path, extra: &[&str]) -> Output {
    bin().arg("report").args(inputs).arg("--out").arg(out).args(extra).output().expect("should start relce-gpu")
}

/// `table.csv` as (task, method) → column → value.
fn read_table(path: &Path) -> HashMap<(String, String), HashMap<String, String>> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(header.join(","), "task,method,seeds,mean,std,iqm,ci_low,ci_high,paper,diff");
    lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            assert_eq!(f.len(), header.len(), "row `{l}`");
            let row: HashMap<String, String> =
                header.iter().zip(&f).map(|(h, v)| (h.to_string(), v.to_string())).collect();
            ((f[0].to_string(), f[1].to_string()), row)
        })
        .collect()
}

fn num(row: &HashMap<String, String>, key: &str) -> f64 {
    row[key].parse().unwrap_or_else(|_| panic!("`{key}` = {:?} is not a number", row[key]))
}

fn assert_close(what: &str, got: f64, want: f64) {
    assert!((got - want).abs() < 1e-9, "{what}: got {got}, expected {want}");
}

#[test]
fn table_holds_hand_computed_means_iqms_and_probabilities() {
    let root = scratch("report-table");
    let mut dirs = write_runs(&root.join("runs"), &hand_runs());
    // A run that never evaluated: listed as missing.
    let missing = root.join("runs/relce-hopper-medium-s3");
    std::fs::create_dir_all(&missing).unwrap();
    std::fs::write(missing.join("config.toml"), config(HOPPER, "relce", 3)).unwrap();
    dirs.push(missing);
    // Mass sweeps of the hopper runs (`eval --sweep mass`): the method and the offline policy, two
    // episodes per value; ReLCE scores 100 − |1 − mass|·100, Adaptive BC 90 − |1 − mass|·200.
    for dir in dirs.iter().filter(|d| d.to_string_lossy().contains(HOPPER) && d.join("eval.csv").is_file()) {
        let algo = if dir.to_string_lossy().contains("relce") { "relce" } else { "adaptive-bc" };
        let mut csv = String::from("factor,value,policy,episode,return,normalized,length\n");
        for value in [0.5, 1.0, 2.0] {
            let score = if algo == "relce" {
                100.0 - (1.0f64 - value).abs() * 100.0
            } else {
                90.0 - (1.0f64 - value).abs() * 200.0
            };
            for (policy, s) in [(algo, score), ("offline", 10.0)] {
                for e in 0..2 {
                    csv.push_str(&format!("mass,{value},{policy},{e},{},{},1000\n", s * 10.0, s + e as f64));
                }
            }
        }
        std::fs::write(dir.join("ood_mass.csv"), csv).unwrap();
    }
    let out = root.join("report");
    let run = report(&dirs, &out, &["--reps", "500"]);
    assert_exit(&run, 0);

    let table = read_table(&out.join("table.csv"));
    let row = |task: &str, method: &str| &table[&(task.to_string(), method.to_string())];
    // (task, method, seeds, mean, sample std, IQM): three seeds, so the IQM cuts nothing.
    let cases = [
        (HOPPER, "relce", 3, 95.0, 5.0, 95.0),
        // Seed 0 is scored by its returns (no normalised score): 80.
        (HOPPER, "adaptive-bc", 3, 94.0, 148f64.sqrt(), 94.0),
        (PENDULUM, "relce", 3, 80.0, 1200f64.sqrt(), 80.0),
        // Seed 2 has no final evaluation: its last evaluation (step 2000, mean 50) scores it.
        (PENDULUM, "adaptive-bc", 3, 60.0, 10.0, 60.0),
    ];
    for (task, method, seeds, mean, std, iqm) in cases {
        let r = row(task, method);
        let what = format!("{task} {method}");
        assert_eq!(r["seeds"], seeds.to_string(), "{what}");
        assert_close(&format!("{what} mean"), num(r, "mean"), mean);
        assert_close(&format!("{what} std"), num(r, "std"), std);
        assert_close(&format!("{what} iqm"), num(r, "iqm"), iqm);
        assert!(num(r, "ci_low") <= iqm && iqm <= num(r, "ci_high"), "{what}: interval {r:?}");
    }
    // The paper's Table 1: hopper-medium-v2, ReLCE 94.74; Adaptive BC on the pendulum 72.67.
    assert_close("paper", num(row(HOPPER, "relce"), "paper"), 94.74);
    assert_close("diff", num(row(HOPPER, "relce"), "diff"), 95.0 - 94.74);
    assert_close("diff", num(row(PENDULUM, "adaptive-bc"), "diff"), 60.0 - 72.67);
    // Over all tasks, six scores each, one cut from each end: ReLCE 40 90 95 100 100 100 → 96.25;
    // Adaptive BC 50 60 70 80 100 102 → 77.5.
    assert_close("relce all", num(row("all", "relce"), "iqm"), 96.25);
    assert_close("adaptive-bc all", num(row("all", "adaptive-bc"), "iqm"), 77.5);
    assert_eq!(row("all", "relce")["seeds"], "6");

    // P(ReLCE > Adaptive BC): hopper 3.5 / 9 (one tie), pendulum 6 / 9, on average 9.5 / 18.
    let poi = std::fs::read_to_string(out.join("poi.csv")).unwrap();
    let p = |task: &str| -> f64 {
        let line =
            poi.lines().find(|l| l.starts_with(&format!("adaptive-bc,{task},"))).unwrap_or_else(|| panic!("{poi}"));
        line.split(',').nth(2).unwrap().parse().unwrap()
    };
    assert_close("poi hopper", p(HOPPER), 3.5 / 9.0);
    assert_close("poi pendulum", p(PENDULUM), 6.0 / 9.0);
    assert_close("poi all", p("all"), 9.5 / 18.0);

    let md = std::fs::read_to_string(out.join("table.md")).unwrap();
    assert!(md.contains("| hopper-medium | 94.0 ± 12.2 (paper: 102.5) | 95.0 ± 5.0 (paper: 94.7) |"), "{md}");
    // The notes name the run without a final evaluation and the missing one.
    assert!(md.contains("adaptive-bc-invertedpendulum-replay-s2") && md.contains("last evaluation (step 2000"), "{md}");
    assert!(md.contains("missing: ReLCE on hopper-medium, seed 3"), "{md}");
    assert!(stderr(&run).contains("missing: ReLCE on hopper-medium, seed 3"), "{}", stderr(&run));

    // One learning curve per task, with interval bands; the HTML holds them inline.
    for task in [HOPPER, PENDULUM] {
        let svg = std::fs::read_to_string(out.join(format!("curve_{task}.svg"))).unwrap();
        assert!(svg.contains("<polygon"), "the 95 % band of {task}");
        assert!(svg.contains("TD3+BC offline policy (step 0)") && svg.contains("COMBO offline policy (step 0)"));
        assert!(out.join(format!("curve_{task}.png")).is_file());
    }
    check_html(&out.join("report.html"));
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    assert_eq!(html.matches("<svg").count(), 3, "both curves and the mass sweep inline");
    // The sweep: both methods side by side, the offline policy's episodes left out; the pendulum
    // has no sweep.
    let ood = std::fs::read_to_string(out.join("ood_hopper-medium_mass.svg")).unwrap();
    assert!(ood.contains("ReLCE (3 seeds)") && ood.contains("Adaptive BC (3 seeds)"), "legend of both methods");
    assert!(out.join("ood_hopper-medium_mass.png").is_file());
    assert!(!out.join(format!("ood_{PENDULUM}_mass.svg")).exists());
    assert!(html.contains("<h2>Protocol</h2>") && html.contains("100 episodes"));
    check_latex(&std::fs::read_to_string(out.join("table.tex")).unwrap(), 2);

    // The same inputs give the same report.
    let again = root.join("again");
    assert_exit(&report(&dirs, &again, &["--reps", "500"]), 0);
    for f in ["table.csv", "poi.csv", "table.md", "table.tex"] {
        crate::runs::assert_same_bytes(&out.join(f), &again.join(f));
    }
}

/// Parses the page with python3's `html.parser`: every non-void element closes in order, and no
/// `src` or `href` points at a network address or a file.
fn check_html(path: &Path) {
    let script = r##"
import sys, html.parser
VOID = {"meta", "br", "hr", "img", "link", "input", "col", "area", "base", "wbr", "source"}
class P(html.parser.HTMLParser):
    def __init__(self):
        super().__init__(); self.stack = []; self.problems = []
    def handle_starttag(self, tag, attrs):
        for k, v in attrs:
            if k in ("src", "href") and not (v or "").startswith(("data:", "#")):
                self.problems.append(f"external {k}={v!r}")
        if tag not in VOID: self.stack.append(tag)
    def handle_startendtag(self, tag, attrs):
        for k, v in attrs:
            if k in ("src", "href") and not (v or "").startswith(("data:", "#")):
                self.problems.append(f"external {k}={v!r}")
    def handle_endtag(self, tag):
        if not self.stack or self.stack[-1] != tag:
            self.problems.append(f"</{tag}> closes {self.stack[-1:] or 'nothing'} at line {self.getpos()[0]}")
        else: self.stack.pop()
p = P(); p.feed(open(sys.argv[1], encoding="utf-8").read()); p.close()
if p.stack: p.problems.append(f"unclosed: {p.stack}")
print("\n".join(p.problems)); sys.exit(1 if p.problems else 0)
"##;
    let out = std::process::Command::new("python3").arg("-c").arg(script).arg(path).output().expect("python3");
    assert!(out.status.success(), "{}: {}", path.display(), String::from_utf8_lossy(&out.stdout));
}

/// Every row of the tabular has its spec's column count, braces balance, and no special character
/// is left unescaped outside the column separators.
fn check_latex(tex: &str, methods: usize) {
    let spec_start = tex.find("\\begin{tabular}{").expect("a tabular") + "\\begin{tabular}{".len();
    let spec = &tex[spec_start..spec_start + tex[spec_start..].find('}').unwrap()];
    let columns = spec.chars().filter(|c| "lcr".contains(*c)).count();
    assert_eq!(columns, methods + 1, "spec `{spec}`");
    let (mut depth, mut prev) = (0i64, ' ');
    for c in tex.chars() {
        if prev != '\\' {
            match c {
                '{' => depth += 1,
                '}' => depth -= 1,
                _ => {}
            }
            assert!(depth >= 0, "a `}}` closes nothing in\n{tex}");
        }
        prev = if prev == '\\' && c == '\\' { ' ' } else { c };
    }
    assert_eq!(depth, 0, "braces balance in\n{tex}");
    let rows: Vec<&str> =
        tex.lines().filter(|l| l.trim_end().ends_with("\\\\") || l.contains("\\\\ \\hline")).collect();
    assert!(rows.len() >= 2, "a header and rows in\n{tex}");
    for row in rows {
        let body = row.split("\\\\").next().unwrap();
        let unescaped = |i: usize| i == 0 || body.as_bytes()[i - 1] != b'\\';
        let cells = body.match_indices('&').filter(|(i, _)| unescaped(*i)).count() + 1;
        assert_eq!(cells, columns, "row `{row}` has {cells} cells");
        for special in ['_', '%', '#'] {
            assert!(body.match_indices(special).all(|(i, _)| !unescaped(i)), "unescaped `{special}` in `{row}`");
        }
    }
}

#[test]
fn latex_and_html_escape_special_characters_of_task_names() {
    let root = scratch("report-escape");
    let task = "odd_task%1&2#<b>";
    let runs = [Hand { task: "odd_task%1&2#<b>", ..hand("relce", HOPPER, 0, 50.0) }];
    let dirs = write_runs(&root.join("runs"), &runs);
    assert_eq!(dirs.len(), 1);
    let out = root.join("report");
    assert_exit(&report(&dirs, &out, &["--reps", "50"]), 0);
    let tex = std::fs::read_to_string(out.join("table.tex")).unwrap();
    assert!(tex.contains("odd\\_task\\%1\\&2\\#<b>"), "{tex}");
    check_latex(&tex, 1);
    check_html(&out.join("report.html"));
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    assert!(html.contains("odd_task%1&amp;2#&lt;b&gt;") && !html.contains(task));
}

#[test]
fn bad_input_exits_2_and_writes_nothing() {
    let root = scratch("report-bad");
    let out = root.join("report");
    // No input.
    let run = report(&[], &out, &[]);
    assert_exit(&run, 2);
    assert!(stderr(&run).contains("no input"), "{}", stderr(&run));
    // A directory without config.toml, and an offline run.
    let empty = root.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let good = write_runs(&root.join("runs"), &[hand("relce", HOPPER, 0, 50.0)]);
    let run = report(&[good[0].clone(), empty.clone()], &out, &[]);
    assert_exit(&run, 2);
    assert!(stderr(&run).contains("empty: not a run directory (no config.toml)"), "{}", stderr(&run));
    let offline = root.join("offline");
    std::fs::create_dir_all(&offline).unwrap();
    std::fs::write(offline.join("config.toml"), config(HOPPER, "combo", 0)).unwrap();
    let run = report(&[good[0].clone(), offline], &out, &[]);
    assert_exit(&run, 2);
    assert!(stderr(&run).contains("a run of `combo`, not an online run"), "{}", stderr(&run));
    // Two runs of the same method, task and seed.
    let twin = write_runs(&root.join("twin"), &[hand("relce", HOPPER, 0, 60.0)]);
    let run = report(&[good[0].clone(), twin[0].clone()], &out, &[]);
    assert_exit(&run, 2);
    assert!(stderr(&run).contains("two runs of relce on hopper-medium with seed 0"), "{}", stderr(&run));
    assert!(!out.exists(), "nothing written for bad input");
}

#[test]
fn experiment_file_reports_its_planned_runs_and_lists_those_not_run() {
    let root = scratch("report-exp");
    let configs = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
    let exp = root.join("tiny.toml");
    let text = format!(
        "[experiment]\nmethods = [\"relce\", \"adaptive-bc\"]\ntasks = [\"{PENDULUM}\"]\nseeds = [0, 1]\nruns_root = {:?}\npipelines = {:?}\n",
        root.join("runs").display().to_string(),
        configs.display().to_string()
    );
    std::fs::write(&exp, text).unwrap();
    let plan = relce_gpu::experiment::plan(&relce_gpu::experiment::read(&exp).unwrap()).unwrap();
    assert_eq!(plan.runs.len(), 4);
    // Three of the four runs finished (their files written by hand into the planned online
    // directories); Adaptive BC's seed 1 did not run.
    let scores = [("relce", 0, 90.0), ("relce", 1, 96.0), ("adaptive-bc", 0, 70.0)];
    for run in &plan.runs {
        let Some(&(_, _, score)) = scores.iter().find(|s| (s.0, s.1) == (run.method.as_str(), run.seed)) else {
            continue;
        };
        let hand =
            Hand { method: "relce", task: PENDULUM, seed: run.seed, score, final_eval: true, returns_only: false };
        let made = write_runs(&root.join("made"), &[hand]);
        let dir = plan.online_dir(run);
        std::fs::create_dir_all(dir).unwrap();
        for f in ["eval.csv", "final_eval.csv"] {
            std::fs::copy(made[0].join(f), dir.join(f)).unwrap();
        }
        std::fs::remove_dir_all(root.join("made")).unwrap();
    }
    let out = root.join("report");
    let run = bin().arg("report").arg(&exp).arg("--out").arg(&out).arg("--reps").arg("100").output().unwrap();
    assert_exit(&run, 0);
    let table = read_table(&out.join("table.csv"));
    let relce = &table[&(PENDULUM.to_string(), "relce".to_string())];
    assert_eq!(relce["seeds"], "2");
    assert_close("relce mean", num(relce, "mean"), 93.0);
    let abc = &table[&(PENDULUM.to_string(), "adaptive-bc".to_string())];
    assert_eq!((abc["seeds"].as_str(), abc["std"].as_str()), ("1", ""), "one seed: no std");
    let md = std::fs::read_to_string(out.join("table.md")).unwrap();
    assert!(md.contains("missing: Adaptive BC on invertedpendulum-replay, seed 1"), "{md}");
    assert!(md.contains("not run (no directory)"), "{md}");
}
