//! Typed run configs: TOML file → `--set`/`--seed`/`--device`/`--run-dir` overrides → a typed,
//! `deny_unknown_fields` struct → cross-field validation → the resolved config. Owns the common `[run]`
//! section that every run has and the error messages (file, line, key, what was expected, "did you
//! mean"). It knows no algorithm: an algorithm adds its sections by implementing [`RunConfig`] on a
//! struct that holds a `run: RunSection` plus its own sections, and registers it with one
//! [`AlgoEntry`] line in `cli/config.rs`. A section's type states its own rules once by
//! implementing [`Validate`]; the config's `validate` runs them under the section's key prefix
//! ([`Validator::section`]).

use std::fmt::Display;
use std::ops::Range;
use std::path::{Path, PathBuf};

pub use crate::compute::DeviceChoice;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use toml::Spanned;
use toml::de::{DeTable, DeValue};

use crate::error::{Error, Result};

/// A complete config of one kind of run: the common `[run]` section plus the algorithm's own
/// sections. Implementors derive `Serialize`/`Deserialize` with `#[serde(deny_unknown_fields)]`.
pub trait RunConfig: Serialize + DeserializeOwned {
    /// The common `[run]` section.
    fn run(&self) -> &RunSection;
    /// The common `[run]` section, mutable (the run machinery fills in the chosen run directory).
    fn run_mut(&mut self) -> &mut RunSection;
    /// Cross-field and range rules that serde's types cannot express, reported through `v`: each
    /// section's own rules via [`Validator::section`] (its type implements [`Validate`]), rules that
    /// span sections via [`Validator::rule`]. The `[run]` section's own rules are checked before
    /// this is called.
    fn validate(&self, v: &mut Validator<'_>) {
        let _ = v;
    }
}

/// The `[run]` section every run has: what runs, where its files go, and how often it logs and
/// checkpoints. Steps are the job's global step (gradient steps for offline training, environment
/// steps for online training and collection). `task` and `algo` are required (see [`resolve`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunSection {
    /// Task name, e.g. `hopper-medium-v2`; part of the run directory's name. Letters, digits, `.`, `_`, `-`.
    pub task: String,
    /// Algorithm, e.g. `combo`; selects which config type the rest of the file is read as.
    pub algo: String,
    /// Master seed (unitless); every RNG stream of the run is derived from it.
    pub seed: u64,
    /// Seeds trained together in one process (`--seeds 0..10`): one run directory per seed, each as
    /// that seed alone would write it, under one group directory (see `run::group`); empty: one run of `seed`. Left out of
    /// the TOML when empty, so a run alone and a group's member write the same `config.toml`.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub seeds: Vec<u64>,
    /// Device: `auto`, `gpu`, `software` or `cpu`.
    pub device: DeviceChoice,
    /// Directory holding datasets (path, relative to the working directory).
    pub data_dir: PathBuf,
    /// Parent directory of automatically named run directories (path).
    pub runs_root: PathBuf,
    /// The exact run directory (path); empty: `<runs_root>/<task>__<algo>__s<seed>__<YYYYmmdd-HHMMSS>`.
    pub run_dir: PathBuf,
    /// Steps between two rows of progress.csv / metrics.jsonl / TensorBoard (steps, ≥ 1).
    pub log_interval: u64,
    /// Steps between two checkpoints (steps; 0: only at the end and on a signal).
    pub checkpoint_interval: u64,
    /// How many of the newest checkpoints to keep, besides the best by evaluation score (count, ≥ 1).
    pub keep_last: usize,
    /// Also checkpoint the large buffers (replay, trajectories), so a resume continues exactly (bool).
    pub checkpoint_buffers: bool,
    /// Write TensorBoard event files (bool).
    pub tensorboard: bool,
    /// Seconds between two plain progress lines when stderr is not a terminal (seconds, > 0).
    pub console_interval_s: f64,
}

impl Default for RunSection {
    fn default() -> Self {
        RunSection {
            task: String::new(),
            algo: String::new(),
            seed: 0,
            seeds: Vec::new(),
            device: DeviceChoice::default(),
            data_dir: PathBuf::from("data"),
            runs_root: PathBuf::from("runs"),
            run_dir: PathBuf::new(),
            log_interval: 1000,
            checkpoint_interval: 10_000,
            keep_last: 3,
            checkpoint_buffers: true,
            tensorboard: true,
            console_interval_s: 30.0,
        }
    }
}

/// The keys of `[run]` that have no default: a file must name them.
const RUN_REQUIRED: [&str; 2] = ["task", "algo"];

impl Validate for RunSection {
    fn rules(&self, v: &mut Section<'_, '_>) {
        let name_ok =
            !self.task.is_empty() && self.task.chars().all(|c| c.is_ascii_alphanumeric() || "._-".contains(c));
        v.rule("task", name_ok, "expected a non-empty name of letters, digits, `.`, `_`, `-`");
        v.rule("seeds", super::group::distinct(&self.seeds), "expected distinct seeds");
        v.rule("log_interval", self.log_interval >= 1, "expected ≥ 1 step");
        v.rule("keep_last", self.keep_last >= 1, "expected ≥ 1 checkpoint");
        v.in_range_open_low("console_interval_s", self.console_interval_s, 0.0, 86_400.0);
    }
}

/// A config section's own range rules, stated once on the section's type and reported through a
/// [`Section`] under the key prefix the config gives it (`sac`, `combo`, `dynamics`, …).
pub trait Validate {
    /// Records every broken rule of this section; keys are relative to the section.
    fn rules(&self, v: &mut Section<'_, '_>);
}

/// Serde form of an optional count that TOML writes as a plain number, 0 meaning none
/// (`dynamics.max_epochs = 0`: no bound). Use with `#[serde(with = "zero_is_none")]`.
pub mod zero_is_none {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(value: &Option<usize>, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_u64(value.unwrap_or(0) as u64)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<usize>, D::Error> {
        let n = usize::deserialize(d)?;
        Ok((n > 0).then_some(n))
    }
}

// ---------------------------------------------------------------------------
// Sources: the file text plus the command-line overrides, in the order they apply.
// ---------------------------------------------------------------------------

/// One `key=value` override from the command line.
#[derive(Debug, Clone)]
pub struct Override {
    /// Dotted key, e.g. `run.seed`.
    pub key: String,
    /// The value as TOML (`3`, `"gpu"`, `[1, 2]`); text that is not valid TOML is taken as a string.
    pub value: String,
    /// How the user wrote it, for messages (`--set run.seed=3`, `--seed 3`).
    pub origin: String,
}

impl Override {
    /// Parses `--set section.key=value`.
    pub fn parse_set(arg: &str) -> Result<Self> {
        let (key, value) =
            arg.split_once('=').ok_or_else(|| Error::Input(format!("--set `{arg}`: expected `section.key=value`")))?;
        let key = key.trim();
        if key.is_empty() || key.split('.').any(|s| s.is_empty()) {
            return Err(Error::Input(format!("--set `{arg}`: expected `section.key=value`")));
        }
        Ok(Self { key: key.to_string(), value: value.trim().to_string(), origin: format!("--set {arg}") })
    }

    /// An override of `key` with a plain string value (quoted as a TOML string).
    pub fn string(key: &str, value: &str, origin: String) -> Self {
        let quoted = toml::Value::String(value.to_string()).to_string();
        Self { key: key.to_string(), value: quoted, origin }
    }
}

/// A config file's text and the overrides that apply on top of it.
#[derive(Debug, Clone)]
pub struct ConfigSource {
    /// The file, as named by the user (used in messages).
    pub file: PathBuf,
    /// Its text.
    pub text: String,
    /// Overrides in the order they apply (later wins).
    pub overrides: Vec<Override>,
}

impl ConfigSource {
    /// Reads `file`; overrides are added by the caller.
    pub fn read(file: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(file).map_err(|e| Error::io("reading config", file, e))?;
        Ok(Self { file: file.to_path_buf(), text, overrides: Vec::new() })
    }

    /// A source from text (tests, configs stored in a run directory).
    pub fn from_text(file: impl Into<PathBuf>, text: impl Into<String>) -> Self {
        Self { file: file.into(), text: text.into(), overrides: Vec::new() }
    }

    /// The value of `run.algo` as the file and overrides give it, before any typed parsing; it
    /// selects the config type (see `cli/config.rs`).
    pub fn algo(&self) -> Result<String> {
        let merged = self.merged()?;
        let index = KeyIndex::build(self, &merged);
        let algo = merged
            .get_ref()
            .iter()
            .find(|(k, _)| k.get_ref() == "run")
            .and_then(|(_, v)| v.get_ref().as_table()?.iter().find(|(k, _)| k.get_ref() == "algo").map(|(_, v)| v));
        match algo.map(|v| v.get_ref()) {
            Some(DeValue::String(s)) => Ok(s.to_string()),
            Some(_) => Err(index.error("run.algo", "expected a string, e.g. `algo = \"combo\"`")),
            None => Err(index.error("run.algo", "missing: every config needs `[run]` with `algo = \"…\"`")),
        }
    }

    /// Refuses a config whose `run.algo` is not `expected`: a job given another job's config, which
    /// typed parsing would report as the other job's sections being unknown fields. `command` names
    /// the command that runs configs of an algo (`combo` → `offline`), for the message.
    pub fn require_algo(&self, expected: &str, command: impl Fn(&str) -> Option<&'static str>) -> Result<()> {
        let algo = self.algo()?;
        if algo == expected {
            return Ok(());
        }
        let this = command(expected).unwrap_or(expected);
        let detail = match command(&algo) {
            Some(other) => format!(
                "this is a config of `relce-gpu {other}` (algo `{algo}`), not of `relce-gpu {this}`: run `relce-gpu {other} --config {}`",
                self.file.display()
            ),
            None => format!("unknown algorithm `{algo}`: `relce-gpu {this}` runs configs with `algo = \"{expected}\"`"),
        };
        let merged = self.merged()?;
        Err(KeyIndex::build(self, &merged).error("run.algo", detail))
    }

    fn origin_of(&self, pos: usize) -> Origin<'_> {
        let base = self.text.len() + 1;
        if pos >= base {
            match self.overrides.get(pos - base) {
                Some(o) => Origin::Override(&o.origin),
                None => Origin::Default,
            }
        } else {
            let line = self.text.as_bytes()[..pos.min(self.text.len())].iter().filter(|&&b| b == b'\n').count() + 1;
            Origin::Line(line)
        }
    }

    /// The file's table with every override inserted; override values carry a span past the end of
    /// the file text (one position per override) so errors can be traced back to them.
    fn merged(&self) -> Result<Spanned<DeTable<'_>>> {
        let mut root = DeTable::parse(&self.text).map_err(|e| {
            let line = e.span().map(|s| self.line_of(s.start));
            Error::Config {
                file: self.file.clone(),
                line,
                key: String::new(),
                detail: format!("TOML syntax: {}", e.message().trim()),
            }
        })?;
        let base = self.text.len() + 1;
        for (i, o) in self.overrides.iter().enumerate() {
            let span = base + i..base + i + 1;
            let value = match DeValue::parse(&o.value) {
                Ok(v) => respan(v.into_inner(), &span),
                // Not TOML: take it as a bare string (`--set run.device=gpu`).
                Err(_) => Spanned::new(span.clone(), DeValue::String(o.value.as_str().into())),
            };
            insert_at(root.get_mut(), &o.key, value, &span).map_err(|detail| Error::Config {
                file: self.file.clone(),
                line: None,
                key: o.key.clone(),
                detail: format!("{detail} (from `{}`)", o.origin),
            })?;
        }
        Ok(root)
    }

    fn line_of(&self, pos: usize) -> usize {
        match self.origin_of(pos) {
            Origin::Line(l) => l,
            _ => 0,
        }
    }
}

enum Origin<'a> {
    Line(usize),
    Override(&'a str),
    Default,
}

fn respan<'i>(value: DeValue<'i>, span: &Range<usize>) -> Spanned<DeValue<'i>> {
    let value = match value {
        DeValue::Array(items) => {
            let mut out = toml::de::DeArray::new();
            for item in items.iter() {
                out.push(respan(item.get_ref().clone(), span));
            }
            DeValue::Array(out)
        }
        DeValue::Table(table) => {
            let mut out = DeTable::new();
            for (k, v) in table.iter() {
                out.insert(Spanned::new(span.clone(), k.get_ref().clone()), respan(v.get_ref().clone(), span));
            }
            DeValue::Table(out)
        }
        other => other,
    };
    Spanned::new(span.clone(), value)
}

/// Inserts `value` at the dotted `key` (creating sections on the way). An override changes a value,
/// never the shape of the config: a section replaced by a value (`--set run=3`) or a value used as a
/// section (`--set run.seed.x=1`) is refused here, naming what the key holds, since serde would later
/// report only a missing or mistyped field somewhere else.
fn insert_at<'i>(
    table: &mut DeTable<'i>,
    key: &str,
    value: Spanned<DeValue<'i>>,
    span: &Range<usize>,
) -> std::result::Result<(), String> {
    let mut table = table;
    let mut parts = key.split('.').peekable();
    let mut path = String::new();
    while let Some(head) = parts.next() {
        if !path.is_empty() {
            path.push('.');
        }
        path.push_str(head);
        let last = parts.peek().is_none();
        // Looked up twice: a failed `iter_mut` lookup would still borrow `table` for the insert.
        if !table.iter().any(|(k, _)| k.get_ref() == head) {
            let rest: Vec<&str> = parts.collect();
            let mut value = value;
            for k in rest.iter().rev() {
                let mut sub = DeTable::new();
                sub.insert(Spanned::new(span.clone(), k.to_string().into()), value);
                value = Spanned::new(span.clone(), DeValue::Table(sub));
            }
            table.insert(Spanned::new(span.clone(), head.to_string().into()), value);
            return Ok(());
        }
        let slot = table.iter_mut().find(|(k, _)| k.get_ref() == head).map(|(_, v)| v).expect("found just above");
        if last {
            let (is_table, new_is_table) =
                (matches!(slot.get_ref(), DeValue::Table(_)), matches!(value.get_ref(), DeValue::Table(_)));
            if is_table && !new_is_table {
                return Err(format!(
                    "a section; an override cannot replace it with {}: set one of its keys, `{path}.KEY=VALUE`",
                    kind(value.get_ref())
                ));
            }
            if !is_table && new_is_table {
                return Err(format!(
                    "`{path}` holds {}, not a section of keys: set `{path}=VALUE`",
                    kind(slot.get_ref())
                ));
            }
            *slot = value;
            return Ok(());
        }
        match slot.get_mut() {
            DeValue::Table(sub) => table = sub,
            other => return Err(format!("`{path}` holds {}, not a section of keys: set `{path}=VALUE`", kind(other))),
        }
    }
    Ok(())
}

/// A TOML value's type with its article, for messages (`an integer`, `a section`).
fn kind(value: &DeValue<'_>) -> &'static str {
    match value {
        DeValue::String(_) => "a string",
        DeValue::Integer(_) => "an integer",
        DeValue::Float(_) => "a float",
        DeValue::Boolean(_) => "a boolean",
        DeValue::Datetime(_) => "a date-time",
        DeValue::Array(_) => "an array",
        DeValue::Table(_) => "a section",
    }
}

/// Every dotted key of the merged table with the spans of its key and its value.
struct KeyIndex<'s> {
    src: &'s ConfigSource,
    entries: Vec<(String, Range<usize>, Range<usize>)>,
}

impl<'s> KeyIndex<'s> {
    fn build(src: &'s ConfigSource, root: &Spanned<DeTable<'_>>) -> Self {
        fn walk(prefix: &str, table: &DeTable<'_>, out: &mut Vec<(String, Range<usize>, Range<usize>)>) {
            for (k, v) in table.iter() {
                let path =
                    if prefix.is_empty() { k.get_ref().to_string() } else { format!("{prefix}.{}", k.get_ref()) };
                out.push((path.clone(), k.span(), v.span()));
                if let DeValue::Table(sub) = v.get_ref() {
                    walk(&path, sub, out);
                }
            }
        }
        let mut entries = Vec::new();
        walk("", root.get_ref(), &mut entries);
        Self { src, entries }
    }

    /// The deepest key whose key span equals, or whose value span contains, `span`.
    fn key_for_span(&self, span: &Range<usize>) -> Option<&str> {
        let mut best: Option<&(String, Range<usize>, Range<usize>)> = None;
        for e in &self.entries {
            let hit = e.1 == *span || (e.2.start <= span.start && span.end <= e.2.end);
            let deeper = best.is_none_or(|b| e.0.matches('.').count() >= b.0.matches('.').count());
            if hit && deeper {
                best = Some(e);
            }
        }
        best.map(|e| e.0.as_str())
    }

    fn value_span(&self, key: &str) -> Option<Range<usize>> {
        self.entries.iter().find(|e| e.0 == key).map(|e| e.2.clone())
    }

    /// A config error at `key`, located by where its value was written.
    fn error(&self, key: &str, detail: impl Display) -> Error {
        let (line, detail) = match self.value_span(key).map(|s| self.src.origin_of(s.start)) {
            Some(Origin::Line(l)) => (Some(l), detail.to_string()),
            Some(Origin::Override(o)) => (None, format!("{detail} (from `{o}`)")),
            Some(Origin::Default) | None => (None, format!("{detail} (the default value)")),
        };
        Error::Config { file: self.src.file.clone(), line, key: key.to_string(), detail }
    }
}

/// Collects the rule violations of the second (validation) stage, each located at its key.
pub struct Validator<'a> {
    index: &'a KeyIndex<'a>,
    errors: Vec<Error>,
}

impl Validator<'_> {
    /// Records an error at `key` unless `ok`; `expected` says what the value must be.
    pub fn rule(&mut self, key: &str, ok: bool, expected: impl Display) {
        if !ok {
            self.errors.push(self.index.error(key, expected));
        }
    }

    /// Records an error unless `lo ≤ value ≤ hi`.
    pub fn in_range<T: PartialOrd + Display>(&mut self, key: &str, value: T, lo: T, hi: T) {
        let ok = lo <= value && value <= hi;
        self.rule(key, ok, format_args!("expected a value in [{lo}, {hi}], got {value}"));
    }

    /// Records an error unless `lo < value ≤ hi`.
    pub fn in_range_open_low<T: PartialOrd + Display>(&mut self, key: &str, value: T, lo: T, hi: T) {
        let ok = lo < value && value <= hi;
        self.rule(key, ok, format_args!("expected a value in ({lo}, {hi}], got {value}"));
    }

    /// Records the broken rules of `section`, its keys under `prefix` (`prefix.key`).
    pub fn section(&mut self, prefix: &str, section: &impl Validate) {
        section.rules(&mut Section { v: self, prefix });
    }

    fn finish(mut self) -> Result<()> {
        let line = |e: &Error| match e {
            Error::Config { line, .. } => line.unwrap_or(usize::MAX),
            _ => usize::MAX,
        };
        self.errors.sort_by_key(line);
        let mut errors = self.errors.into_iter();
        let Some(first) = errors.next() else {
            return Ok(());
        };
        let rest: Vec<String> = errors.map(|e| e.to_string()).collect();
        if rest.is_empty() {
            return Err(first);
        }
        match first {
            Error::Config { file, line, key, detail } => Err(Error::Config {
                file,
                line,
                key,
                detail: format!("{detail}\nand {} more:\n  {}", rest.len(), rest.join("\n  ")),
            }),
            other => Err(other),
        }
    }
}

/// A [`Validator`] scoped to one section: the same rules with keys relative to the section.
pub struct Section<'v, 'a> {
    v: &'v mut Validator<'a>,
    prefix: &'v str,
}

impl Section<'_, '_> {
    fn key(&self, key: &str) -> String {
        format!("{}.{key}", self.prefix)
    }

    /// [`Validator::rule`] at `prefix.key`.
    pub fn rule(&mut self, key: &str, ok: bool, expected: impl Display) {
        let key = self.key(key);
        self.v.rule(&key, ok, expected);
    }

    /// [`Validator::in_range`] at `prefix.key`.
    pub fn in_range<T: PartialOrd + Display>(&mut self, key: &str, value: T, lo: T, hi: T) {
        let key = self.key(key);
        self.v.in_range(&key, value, lo, hi);
    }

    /// [`Validator::in_range_open_low`] at `prefix.key`.
    pub fn in_range_open_low<T: PartialOrd + Display>(&mut self, key: &str, value: T, lo: T, hi: T) {
        let key = self.key(key);
        self.v.in_range_open_low(&key, value, lo, hi);
    }

    /// Records an error at `prefix.key` unless `widths` is a non-empty list of widths ≥ 1 (a width
    /// of 0 would make an empty layer).
    pub fn widths(&mut self, key: &str, widths: &[usize]) {
        self.rule(key, !widths.is_empty(), "expected at least one hidden layer");
        self.rule(key, widths.is_empty() || !widths.contains(&0), "expected widths ≥ 1");
    }
}

/// Reads `src` as a config with no common `[run]` section (the pipeline's own file): overrides
/// applied and typed parsing, with the same error messages (a `[run]` it has needs `task` and `algo`).
pub fn resolve_plain<T: DeserializeOwned>(src: &ConfigSource) -> Result<T> {
    let merged = src.merged()?;
    let index = KeyIndex::build(src, &merged);
    finite_numbers(&index, merged.get_ref(), "")?;
    let required = run_required(src, &merged);
    let config = T::deserialize(toml::de::Deserializer::from(merged)).map_err(|e| serde_error(src, &index, &e))?;
    required?;
    Ok(config)
}

/// Reads `src` as config type `C`: overrides applied, typed parsing, then `[run]` and `C`'s rules.
pub fn resolve<C: RunConfig>(src: &ConfigSource) -> Result<C> {
    let merged = src.merged()?;
    let index = KeyIndex::build(src, &merged);
    finite_numbers(&index, merged.get_ref(), "")?;
    let required = run_required(src, &merged);
    let config: C = C::deserialize(toml::de::Deserializer::from(merged)).map_err(|e| serde_error(src, &index, &e))?;
    required?;
    let mut v = Validator { index: &index, errors: Vec::new() };
    v.section("run", config.run());
    config.validate(&mut v);
    v.finish()?;
    Ok(config)
}

/// Refuses a float that no config field can use: TOML's `inf` and `nan`, and values beyond f32's range
/// (which an f32 field would read as infinite). Checked on the merged text, before typed parsing,
/// so every section of every config gets it without a rule per field.
fn finite_numbers(index: &KeyIndex<'_>, table: &DeTable<'_>, prefix: &str) -> Result<()> {
    for (k, v) in table.iter() {
        let key = if prefix.is_empty() { k.get_ref().to_string() } else { format!("{prefix}.{}", k.get_ref()) };
        let mut values = vec![v.get_ref()];
        while let Some(value) = values.pop() {
            match value {
                DeValue::Float(f) => {
                    let x = f.as_str().replace('_', "").parse::<f64>().unwrap_or(f64::NAN);
                    if !(x.is_finite() && x.abs() <= f64::from(f32::MAX)) {
                        let detail = format!("expected a finite number (|x| ≤ 3.4e38), got `{}`", f.as_str());
                        return Err(index.error(&key, detail));
                    }
                }
                DeValue::Array(items) => values.extend(items.iter().map(|item| item.get_ref())),
                DeValue::Table(inner) => finite_numbers(index, inner, &key)?,
                _ => {}
            }
        }
    }
    Ok(())
}

/// The error serde gives for a missing field, for the `[run]` keys that have no default
/// (`RUN_REQUIRED`); a file without `[run]` is left to serde (`missing field `run``).
fn run_required(src: &ConfigSource, merged: &Spanned<DeTable<'_>>) -> Result<()> {
    let Some(run) = merged.get_ref().iter().find(|(k, _)| k.get_ref() == "run").map(|(_, v)| v) else {
        return Ok(());
    };
    let DeValue::Table(table) = run.get_ref() else {
        return Ok(());
    };
    match RUN_REQUIRED.iter().find(|key| !table.iter().any(|(k, _)| k.get_ref() == **key)) {
        Some(key) => {
            let line = match src.origin_of(run.span().start) {
                Origin::Line(l) => Some(l),
                _ => None,
            };
            let detail = format!("missing field `{key}`");
            Err(Error::Config { file: src.file.clone(), line, key: format!("run.{key}"), detail })
        }
        None => Ok(()),
    }
}

/// The resolved config as TOML (defaults filled in), as written to a run's `config.toml`.
pub fn to_toml<C: RunConfig>(config: &C) -> Result<String> {
    toml::to_string(config).map_err(|e| Error::Input(format!("config cannot be written as TOML: {e}")))
}

fn serde_error(src: &ConfigSource, index: &KeyIndex<'_>, e: &toml::de::Error) -> Error {
    let message = e.message().trim().to_string();
    let span = e.span();
    let mut key = span.as_ref().and_then(|s| index.key_for_span(s)).unwrap_or("").to_string();
    let mut detail = message.clone();
    let names = backticked(&message);
    if message.starts_with("unknown field") || message.starts_with("unknown variant") {
        if let Some((unknown, candidates)) = names.split_first()
            && let Some(best) = suggest(unknown, candidates)
        {
            detail = format!("{message}; did you mean `{best}`?");
        }
    } else if message.starts_with("missing field")
        && let Some(field) = names.first()
    {
        key = if key.is_empty() { field.clone() } else { format!("{key}.{field}") };
    }
    let (line, detail) = match span.map(|s| src.origin_of(s.start)) {
        Some(Origin::Line(l)) => (Some(l), detail),
        Some(Origin::Override(o)) => (None, format!("{detail} (from `{o}`)")),
        Some(Origin::Default) | None => (None, detail),
    };
    Error::Config { file: src.file.clone(), line, key, detail }
}

/// The `backtick-quoted` words of a serde message, in order.
fn backticked(message: &str) -> Vec<String> {
    message.split('`').skip(1).step_by(2).map(str::to_string).collect()
}

/// The candidate closest to `word`, if it is close enough to be a likely typo.
pub fn suggest<'a>(word: &str, candidates: &'a [String]) -> Option<&'a str> {
    candidates
        .iter()
        .map(|c| (strsim::damerau_levenshtein(word, c), c))
        .filter(|(d, c)| *d <= 2.max(c.len() / 3))
        .min_by_key(|(d, _)| *d)
        .map(|(_, c)| c.as_str())
}

/// One config type the CLI can read, selected by the file's `run.algo`.
pub struct AlgoEntry {
    /// The `run.algo` value.
    pub algo: &'static str,
    /// Resolves a source as this entry's type and renders it.
    pub render: fn(&ConfigSource, Format) -> Result<String>,
}

/// Output format of `config print`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// TOML, as written to a run's `config.toml`.
    Toml,
    /// JSON, for tools without a TOML parser.
    Json,
}

impl AlgoEntry {
    /// The entry for config type `C` under `algo`.
    pub const fn of<C: RunConfig>(algo: &'static str) -> Self {
        Self { algo, render: render::<C> }
    }
}

fn render<C: RunConfig>(src: &ConfigSource, format: Format) -> Result<String> {
    let config: C = resolve(src)?;
    match format {
        Format::Toml => to_toml(&config),
        Format::Json => serde_json::to_string_pretty(&config)
            .map(|s| s + "\n")
            .map_err(|e| Error::Input(format!("config cannot be written as JSON: {e}"))),
    }
}

/// Finds the entry for `src`'s `run.algo` in `entries`, or says which algorithms exist.
pub fn select<'e>(src: &ConfigSource, entries: &'e [AlgoEntry]) -> Result<&'e AlgoEntry> {
    let algo = src.algo()?;
    if let Some(e) = entries.iter().find(|e| e.algo == algo) {
        return Ok(e);
    }
    let names: Vec<String> = entries.iter().map(|e| e.algo.to_string()).collect();
    let hint = suggest(&algo, &names).map(|s| format!("; did you mean `{s}`?")).unwrap_or_default();
    let merged = src.merged()?;
    let index = KeyIndex::build(src, &merged);
    Err(index.error("run.algo", format!("unknown algorithm `{algo}`, expected one of {}{hint}", quoted_list(&names))))
}

fn quoted_list(names: &[String]) -> String {
    names.iter().map(|n| format!("`{n}`")).collect::<Vec<_>>().join(", ")
}
