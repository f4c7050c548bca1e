//! Dynamics perturbation: which model parameters an episode runs under (SPEC decisions 3-5 and §4).
//!
//! A [`PerturbationSpec`] says, per factor, whether it is fixed or drawn per episode from a set; at each
//! reset it yields one [`Perturbation`] (the values, logged with the episode). [`Nominal`] keeps the
//! unperturbed parameters and writes `nominal × ratio` into the model every time, so nothing drifts and
//! ratio 1 restores the nominal value bit for bit. Foot length is different: it changes geometry, so it is
//! applied by editing the MJCF text and compiling a new model ([`scale_foot_mjcf`]), never by patching
//! compiled fields. This file decides values; the environment applies them at reset.

use serde::{Deserialize, Serialize};

use super::ffi::Simulation;
use super::task::Task;
use crate::compute::rng::HostStream;
use crate::error::{Error, Result};

/// A factor of a perturbation: fixed, or drawn uniformly from a set at every reset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Ratio {
    /// The same ratio in every episode.
    Fixed(f64),
    /// One element drawn uniformly per episode.
    Choice(Vec<f64>),
}

impl Ratio {
    fn draw(&self, rng: &mut HostStream) -> f64 {
        match self {
            Ratio::Fixed(r) => *r,
            Ratio::Choice(set) => set[rng.choose_index(set.len())],
        }
    }

    /// The ratios it can take.
    pub fn values(&self) -> &[f64] {
        match self {
            Ratio::Fixed(r) => std::slice::from_ref(r),
            Ratio::Choice(set) => set,
        }
    }
}

/// How an environment's dynamics are chosen for each episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PerturbationSpec {
    /// Scales every `body_mass`.
    pub mass: Ratio,
    /// Scales every `dof_damping`.
    pub damping: Ratio,
    /// Scales the sliding friction (`geom_friction[:, 0]`) of every geom.
    pub friction: Ratio,
    /// Scales the foot capsule's length about its centre (model rebuilt from MJCF); fixed for the
    /// environment's lifetime.
    pub foot: f64,
    /// Also scale `body_inertia` by the mass ratio (off in ReLCE, SPEC §4).
    pub scale_inertia: bool,
}

impl PerturbationSpec {
    /// The nominal model in every episode.
    pub fn nominal() -> PerturbationSpec {
        PerturbationSpec::fixed(Perturbation::NOMINAL)
    }

    /// The same perturbation in every episode (evaluation and out-of-distribution sweeps).
    pub fn fixed(p: Perturbation) -> PerturbationSpec {
        PerturbationSpec {
            mass: Ratio::Fixed(p.mass),
            damping: Ratio::Fixed(p.damping),
            friction: Ratio::Fixed(p.friction),
            foot: p.foot,
            scale_inertia: p.scale_inertia,
        }
    }

    /// ReLCE's online distribution: one mass and one independent damping ratio per episode, each from
    /// {0.75, 0.85, 1, 1.15, 1.25}; pendulum: mass from {0.25, …, 5} only.
    pub fn training(task: Task) -> PerturbationSpec {
        let choice = |set: &[f64]| {
            if set.len() == 1 { Ratio::Fixed(set[0]) } else { Ratio::Choice(set.to_vec()) }
        };
        PerturbationSpec {
            mass: choice(task.training_mass_ratios()),
            damping: choice(task.training_damping_ratios()),
            friction: Ratio::Fixed(1.0),
            foot: 1.0,
            scale_inertia: false,
        }
    }

    /// Parses `nominal`, `random` (the training distribution) or `key=value[,key=value…]` with keys
    /// `mass`, `damping`, `friction`, `foot` (fixed ratios) and `inertia` (`true`/`false`); unnamed
    /// factors stay nominal.
    pub fn parse(text: &str, task: Task) -> Result<PerturbationSpec> {
        let bad = |detail: String| Error::Env { task: task.name().into(), detail };
        match text.trim() {
            "nominal" | "" => return Ok(PerturbationSpec::nominal()),
            "random" => return Ok(PerturbationSpec::training(task)),
            _ => {}
        }
        let mut p = Perturbation::NOMINAL;
        for item in text.split(',') {
            let (key, value) = item
                .split_once('=')
                .ok_or_else(|| bad(format!("perturbation `{item}`: expected key=value (e.g. mass=1.25)")))?;
            let (key, value) = (key.trim(), value.trim());
            if key == "inertia" {
                p.scale_inertia = value
                    .parse()
                    .map_err(|_| bad(format!("perturbation `inertia={value}`: expected true or false")))?;
                continue;
            }
            let ratio: f64 =
                value.parse().map_err(|_| bad(format!("perturbation `{key}={value}`: the ratio is not a number")))?;
            match key {
                "mass" => p.mass = ratio,
                "damping" => p.damping = ratio,
                "friction" => p.friction = ratio,
                "foot" => p.foot = ratio,
                _ => {
                    return Err(bad(format!(
                        "perturbation key `{key}`: expected mass, damping, friction, foot or inertia"
                    )));
                }
            }
        }
        let spec = PerturbationSpec::fixed(p);
        spec.validate(task)?;
        Ok(spec)
    }

    /// Checks that every ratio is finite and positive, sets are non-empty, and a foot change is defined
    /// for the task.
    pub fn validate(&self, task: Task) -> Result<()> {
        let bad = |detail: String| Error::Env { task: task.name().into(), detail };
        for (name, ratio) in [("mass", &self.mass), ("damping", &self.damping), ("friction", &self.friction)] {
            if ratio.values().is_empty() {
                return Err(bad(format!("perturbation `{name}`: the set of ratios is empty")));
            }
            if let Some(r) = ratio.values().iter().find(|r| !(r.is_finite() && **r > 0.0)) {
                return Err(bad(format!("perturbation `{name}`: ratio {r} is not a finite positive number")));
            }
        }
        if !(self.foot.is_finite() && self.foot > 0.0) {
            return Err(bad(format!("perturbation `foot`: ratio {} is not a finite positive number", self.foot)));
        }
        if self.foot != 1.0 && task.foot_geoms().is_empty() {
            return Err(bad("perturbation `foot` is defined only for hopper and walker2d".into()));
        }
        Ok(())
    }

    /// Every perturbation the spec can yield: each combination of its mass, damping and friction
    /// ratios (mass varying slowest, friction fastest); one for a fixed spec, the 25 (mass, damping)
    /// pairs of the training distribution for hopper-style tasks, the 8 masses for the pendulum.
    pub fn support(&self) -> Vec<Perturbation> {
        let mut all = Vec::new();
        for &mass in self.mass.values() {
            for &damping in self.damping.values() {
                for &friction in self.friction.values() {
                    all.push(Perturbation {
                        mass,
                        damping,
                        friction,
                        foot: self.foot,
                        scale_inertia: self.scale_inertia,
                    });
                }
            }
        }
        all
    }

    /// `episodes` perturbations spread evenly over [`PerturbationSpec::support`], round-robin:
    /// episode k runs under element k mod n (100 episodes over 25 pairs: 4 each; over 8 masses: 13
    /// for the first four, 12 for the others). Nothing is drawn.
    pub fn spread(&self, episodes: usize) -> Vec<Perturbation> {
        let support = self.support();
        (0..episodes).map(|k| support[k % support.len()]).collect()
    }

    /// Draws the next episode's perturbation: mass, then damping, then friction; fixed factors consume
    /// no random numbers.
    pub fn draw(&self, rng: &mut HostStream) -> Perturbation {
        Perturbation {
            mass: self.mass.draw(rng),
            damping: self.damping.draw(rng),
            friction: self.friction.draw(rng),
            foot: self.foot,
            scale_inertia: self.scale_inertia,
        }
    }
}

/// The dynamics one episode runs under, as ratios to the nominal model.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Perturbation {
    /// Ratio applied to every body mass.
    pub mass: f64,
    /// Ratio applied to every dof damping.
    pub damping: f64,
    /// Ratio applied to every geom's sliding friction.
    pub friction: f64,
    /// Ratio applied to the foot capsule's length.
    pub foot: f64,
    /// Whether body inertias were scaled with mass.
    pub scale_inertia: bool,
}

impl Perturbation {
    /// The unperturbed model.
    pub const NOMINAL: Perturbation =
        Perturbation { mass: 1.0, damping: 1.0, friction: 1.0, foot: 1.0, scale_inertia: false };
}

/// The nominal values of the parameters perturbations touch, copied from the model at construction.
#[derive(Debug, Clone, PartialEq)]
pub struct Nominal {
    /// `body_mass` (nbody).
    pub body_mass: Vec<f64>,
    /// `body_inertia` (nbody × 3).
    pub body_inertia: Vec<f64>,
    /// `dof_damping` (nv).
    pub dof_damping: Vec<f64>,
    /// `geom_friction` (ngeom × 3).
    pub geom_friction: Vec<f64>,
}

impl Nominal {
    /// Copies the current values of `sim`'s model.
    pub fn capture(sim: &Simulation) -> Nominal {
        let m = sim.model();
        Nominal {
            body_mass: m.body_mass().to_vec(),
            body_inertia: m.body_inertia().to_vec(),
            dof_damping: m.dof_damping().to_vec(),
            geom_friction: m.geom_friction().to_vec(),
        }
    }

    /// Writes `nominal × ratio` into every field a perturbation touches (inertia: × mass ratio only when
    /// `scale_inertia`, else nominal). Foot length is a property of the model itself and is not applied here.
    pub fn apply(&self, sim: &mut Simulation, p: &Perturbation) {
        for (m, &n) in sim.body_mass_mut().iter_mut().zip(&self.body_mass) {
            *m = n * p.mass;
        }
        let inertia_ratio = if p.scale_inertia { p.mass } else { 1.0 };
        for (i, &n) in sim.body_inertia_mut().iter_mut().zip(&self.body_inertia) {
            *i = n * inertia_ratio;
        }
        for (d, &n) in sim.dof_damping_mut().iter_mut().zip(&self.dof_damping) {
            *d = n * p.damping;
        }
        for (k, (f, &n)) in sim.geom_friction_mut().iter_mut().zip(&self.geom_friction).enumerate() {
            *f = if k % 3 == 0 { n * p.friction } else { n };
        }
    }
}

/// Returns `xml` with the `fromto` capsule of every geom named in `geoms` scaled by `scale` about its
/// centre. Errors name the geom when it is missing or has no six-number `fromto`.
pub fn scale_foot_mjcf(xml: &str, geoms: &[&str], scale: f64) -> std::result::Result<String, String> {
    let mut out = xml.to_string();
    for name in geoms {
        let needle = format!("name=\"{name}\"");
        let at = out.find(&needle).ok_or_else(|| format!("no geom named `{name}`"))?;
        let start = out[..at].rfind('<').ok_or_else(|| format!("geom `{name}`: no opening tag"))?;
        let end = at + out[at..].find('>').ok_or_else(|| format!("geom `{name}`: unterminated tag"))?;
        let tag = &out[start..end];
        if !tag.starts_with("<geom") {
            return Err(format!(
                "`{name}` names a `{}` element, not a geom",
                tag.split_whitespace().next().unwrap_or("")
            ));
        }
        let key = "fromto=\"";
        let v0 = tag.find(key).ok_or_else(|| format!("geom `{name}` has no fromto attribute"))? + key.len();
        let v1 = v0 + tag[v0..].find('"').ok_or_else(|| format!("geom `{name}`: unterminated fromto"))?;
        let nums: Vec<f64> = tag[v0..v1]
            .split_whitespace()
            .map(str::parse)
            .collect::<std::result::Result<_, _>>()
            .map_err(|_| format!("geom `{name}`: fromto `{}` is not six numbers", &tag[v0..v1]))?;
        if nums.len() != 6 {
            return Err(format!("geom `{name}`: fromto `{}` is not six numbers", &tag[v0..v1]));
        }
        let scaled: Vec<String> = (0..6)
            .map(|i| {
                let centre = 0.5 * (nums[i % 3] + nums[i % 3 + 3]);
                format!("{}", centre + (nums[i] - centre) * scale)
            })
            .collect();
        out.replace_range(start + v0..start + v1, &scaled.join(" "));
    }
    Ok(out)
}
