//! The dynamics ensemble: its loss and gradients against an f64 reference, the learned log-variance
//! bounds, early stopping and elites, learning a noisy linear system, termination rules, rollouts
//! (each row's step from one elite), the artifact round trip and its errors, and cpu vs the
//! software adapter for a training epoch.

use relce_gpu::algo::combo::dynamics::{DynamicsConfig, EarlyStopping, EnsembleDynamics};
use relce_gpu::algo::combo::rollout::UniformActions;
use relce_gpu::algo::combo::termination::is_terminal;
use relce_gpu::compute::rng::HostStream;
use relce_gpu::compute::{Device, DeviceChoice};
use relce_gpu::env::Task;

fn device(choice: DeviceChoice) -> Device {
    Device::new(choice).unwrap_or_else(|e| panic!("cannot open {choice:?} device: {e}"))
}

/// E = 3, hidden [7, 9]: awkward sizes, large decays so the decay term matters.
fn tiny_config(obs: usize, act: usize) -> DynamicsConfig {
    let mut c = DynamicsConfig::new(obs, act);
    c.members = 3;
    c.elites = 2;
    c.hidden = vec![7, 9];
    c.weight_decays = vec![0.05, 0.1, 0.2];
    c.batch = 13;
    c.spec.rollout_chunk = 32;
    c
}

fn uniform(stream: &mut HostStream, n: usize, lo: f32, hi: f32) -> Vec<f32> {
    (0..n).map(|_| stream.uniform(lo, hi)).collect()
}

// -------------------------------------------------------------------------------------------------
// f64 reference of the SPEC §5.2 loss
// -------------------------------------------------------------------------------------------------

/// The ensemble's parameters in f64: per layer (weight (E, I, O), bias (E, O)), then max, min.
#[derive(Clone)]
struct Params {
    layers: Vec<super::HostLayer>,
    max: Vec<f64>,
    min: Vec<f64>,
}

fn read_params(dev: &mut Device, model: &EnsembleDynamics) -> Params {
    let f64s = |v: Vec<f32>| v.into_iter().map(f64::from).collect::<Vec<f64>>();
    let layers = super::read_layers(dev, &model.mlp);
    Params {
        layers,
        max: f64s(dev.read(model.max_logvar.value).unwrap()),
        min: f64s(dev.read(model.min_logvar.value).unwrap()),
    }
}

fn softplus(x: f64) -> f64 {
    x.max(0.0) + (-x.abs()).exp().ln_1p()
}

/// Σ_e mean[(μ − y)²e^{−lv} + lv] + Σ_k wd_k·½ΣW² + c·Σmax − c·Σmin, in f64.
fn reference_loss(p: &Params, config: &DynamicsConfig, x: &[f64], y: &[f64], rows: usize) -> f64 {
    let (e, d) = (config.members, config.out_dim());
    let mut nll = 0.0;
    for m in 0..e {
        for r in 0..rows {
            let mut h: Vec<f64> = x[(m * rows + r) * config.in_dim()..][..config.in_dim()].to_vec();
            for (k, (w, b, i, o)) in p.layers.iter().enumerate() {
                let mut z: Vec<f64> = (0..*o).map(|j| b[m * o + j]).collect();
                for (a, hv) in h.iter().enumerate() {
                    for (j, zj) in z.iter_mut().enumerate() {
                        *zj += hv * w[(m * i + a) * o + j];
                    }
                }
                if k + 1 < p.layers.len() {
                    z.iter_mut().for_each(|v| *v /= 1.0 + (-*v).exp());
                }
                h = z;
            }
            for j in 0..d {
                let (mu, raw) = (h[j], h[d + j]);
                let t = p.max[j] - softplus(p.max[j] - raw);
                let lv = p.min[j] + softplus(t - p.min[j]);
                nll += (mu - y[(m * rows + r) * d + j]).powi(2) * (-lv).exp() + lv;
            }
        }
    }
    let decay: f64 = p
        .layers
        .iter()
        .zip(&config.weight_decays)
        .map(|((w, ..), &wd)| f64::from(wd) * 0.5 * w.iter().map(|v| v * v).sum::<f64>())
        .sum();
    let c = f64::from(config.spec.logvar_penalty);
    nll / (rows * d) as f64 + decay + c * p.max.iter().sum::<f64>() - c * p.min.iter().sum::<f64>()
}

#[test]
fn ensemble_loss_and_gradients_match_f64_reference() {
    let mut dev = device(DeviceChoice::Cpu);
    let mut config = tiny_config(5, 2);
    // Bounds close to the outputs so both sides of the soft clamp carry gradient.
    config.spec.max_logvar_init = 0.3;
    config.spec.min_logvar_init = -0.4;
    let model = EnsembleDynamics::new(&mut dev, "dyn", config.clone(), 7).unwrap();
    let rows = 13;
    let mut s = HostStream::new(3, "data");
    let x = uniform(&mut s, 3 * rows * 7, -2.0, 2.0);
    let y = uniform(&mut s, 3 * rows * 6, -1.0, 1.0);
    let loss = model.loss_and_gradients(&mut dev, &x, &y).unwrap();
    let (x64, y64): (Vec<f64>, Vec<f64>) =
        (x.iter().map(|&v| v.into()).collect(), y.iter().map(|&v| v.into()).collect());
    let params = read_params(&mut dev, &model);
    let want = reference_loss(&params, &config, &x64, &y64, rows);
    assert!((f64::from(loss) - want).abs() <= 1e-5 * want.abs().max(1.0), "loss {loss} vs f64 reference {want}");

    // Central differences of the reference w.r.t. a few weights and biases of every layer and
    // every element of both bounds, against the device gradients.
    let fd = |perturb: &dyn Fn(&mut Params, f64)| {
        let h = 1e-5;
        let (mut up, mut down) = (params.clone(), params.clone());
        perturb(&mut up, h);
        perturb(&mut down, -h);
        (reference_loss(&up, &config, &x64, &y64, rows) - reference_loss(&down, &config, &x64, &y64, rows)) / (2.0 * h)
    };
    let check = |name: &str, got: f32, want: f64| {
        assert!(
            (f64::from(got) - want).abs() <= 2e-4 + 2e-3 * want.abs(),
            "d loss / d {name}: device {got} vs f64 central difference {want}"
        );
    };
    for (k, layer) in model.mlp.layers.iter().enumerate() {
        let dw = dev.read(layer.weight.grad().unwrap()).unwrap();
        let db = dev.read(layer.bias.as_ref().unwrap().grad().unwrap()).unwrap();
        for idx in [0, dw.len() / 2 + 1, dw.len() - 1] {
            check(&format!("l{k}.weight[{idx}]"), dw[idx], fd(&|p: &mut Params, h| p.layers[k].0[idx] += h));
        }
        for idx in [0, db.len() - 1] {
            check(&format!("l{k}.bias[{idx}]"), db[idx], fd(&|p: &mut Params, h| p.layers[k].1[idx] += h));
        }
    }
    let (dmax, dmin) =
        (dev.read(model.max_logvar.grad().unwrap()).unwrap(), dev.read(model.min_logvar.grad().unwrap()).unwrap());
    for j in 0..config.out_dim() {
        check(&format!("max_logvar[{j}]"), dmax[j], fd(&|p: &mut Params, h| p.max[j] += h));
        check(&format!("min_logvar[{j}]"), dmin[j], fd(&|p: &mut Params, h| p.min[j] += h));
    }
}

#[test]
fn far_bounds_pass_only_the_penalty_gradient_and_tight_bounds_cap_the_noise() {
    let mut dev = device(DeviceChoice::Cpu);
    let mut config = tiny_config(5, 2);
    config.spec.max_logvar_init = 40.0;
    config.spec.min_logvar_init = -40.0;
    let model = EnsembleDynamics::new(&mut dev, "dyn", config.clone(), 7).unwrap();
    let mut s = HostStream::new(3, "data");
    let (x, y) = (uniform(&mut s, 3 * 13 * 7, -1.0, 1.0), uniform(&mut s, 3 * 13 * 6, -1.0, 1.0));
    let loss_far = model.loss_and_gradients(&mut dev, &x, &y).unwrap();
    // Far from the outputs the clamp is the identity: the bounds' gradients are the penalty's ±0.01.
    for (name, grad, want) in
        [("max", model.max_logvar.grad().unwrap(), 0.01f32), ("min", model.min_logvar.grad().unwrap(), -0.01)]
    {
        for g in dev.read(grad).unwrap() {
            assert!((g - want).abs() < 1e-6, "{name}_logvar gradient {g}, expected the penalty's {want}");
        }
    }
    // Raising max by 1 raises the loss by 0.01 per output dimension (the clamp stays inactive).
    dev.write(model.max_logvar.value, &[41.0; 6]).unwrap();
    let loss_higher = model.loss_and_gradients(&mut dev, &x, &y).unwrap();
    assert!((loss_higher - loss_far - 0.06).abs() < 1e-4, "penalty: loss {loss_far} → {loss_higher}");

    // Imagined noise has std ≤ e^{max/2}: with max −20 two draws agree to ~1e-4, with max 2 they
    // differ. A pendulum-shaped model (obs 4, act 1), since a step applies a task's termination rule.
    let spread = |max: f32| {
        let mut c = tiny_config(4, 1);
        c.spec.max_logvar_init = max;
        c.spec.min_logvar_init = max - 10.0;
        let mut dev = device(DeviceChoice::Cpu);
        let mut m = EnsembleDynamics::new(&mut dev, "dyn", c, 7).unwrap();
        m.elites = vec![1, 1]; // one member, so only the noise differs between draws
        let (obs, act) = (vec![0.05; 4 * 6], vec![0.1; 6]);
        let a = m.step(&mut dev, Task::InvertedPendulum, &obs, &act).unwrap();
        let b = m.step(&mut dev, Task::InvertedPendulum, &obs, &act).unwrap();
        a.next_obs
            .iter()
            .chain(&a.reward)
            .zip(b.next_obs.iter().chain(&b.reward))
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max)
    };
    let (tight, loose) = (spread(-20.0), spread(2.0));
    assert!(tight < 6.0 * 2.0 * (-10.0f32).exp(), "max_logvar −20 but draws differ by {tight}");
    assert!(loose > 0.1, "max_logvar 2 but draws differ by only {loose}");
}

#[test]
fn early_stopping_needs_one_percent_and_elites_are_the_lowest_best_losses() {
    let mut stop = EarlyStopping::new(3, 0.01, 2);
    assert_eq!(stop.update(&[1.0, 0.5, 2.0]), vec![0, 1, 2], "everyone improves on 1e10");
    // Member 1 improves by 0.5 % (not enough), member 2 by 5 %.
    assert_eq!(stop.update(&[1.0, 0.4975, 1.9]), vec![2]);
    assert_eq!(stop.best, vec![1.0, 0.5, 1.9], "a non-improving epoch must not move the best");
    assert!(!stop.should_stop());
    assert!(stop.update(&[1.2, 0.499, 1.89]).is_empty());
    assert!(!stop.should_stop(), "one epoch without improvement of patience 2");
    assert!(stop.update(&[0.995, 0.6, 1.9]).is_empty());
    assert!(stop.should_stop(), "two epochs without improvement of patience 2");
    assert_eq!(stop.elites(2), vec![1, 0], "member 1 is best (0.5), then 0 (1.0)");
    assert_eq!(stop.update(&[0.1, 0.6, 1.9]), vec![0]);
    assert!(!stop.should_stop(), "an improvement resets the count");
    assert_eq!(stop.elites(2), vec![0, 1]);
}

/// s' = A s + B a + 0.01·noise, r = c·s (obs 3, act 2): N rows of model inputs and targets.
fn linear_system(n: usize, seed: u64) -> (Vec<f32>, Vec<f32>) {
    let a = [[0.9, 0.1, 0.0], [-0.2, 1.0, 0.1], [0.0, 0.3, 0.8]];
    let b = [[0.5, 0.0], [0.0, -0.4], [0.2, 0.2]];
    let c = [1.0, -0.5, 0.25];
    let mut s = HostStream::new(seed, "linear");
    let (mut inputs, mut targets) = (Vec::new(), Vec::new());
    for _ in 0..n {
        let obs: Vec<f32> = (0..3).map(|_| s.uniform(-1.0, 1.0)).collect();
        let act: Vec<f32> = (0..2).map(|_| s.uniform(-1.0, 1.0)).collect();
        for i in 0..3 {
            let next = (0..3).map(|j| a[i][j] * obs[j]).sum::<f32>() + (0..2).map(|j| b[i][j] * act[j]).sum::<f32>();
            targets.push(next + 0.01 * s.normal() - obs[i]);
        }
        targets.push((0..3).map(|j| c[j] * obs[j]).sum());
        inputs.extend(obs.iter().chain(&act));
    }
    (inputs, targets)
}

fn rows(data: &[f32], cols: usize, index: &[usize]) -> Vec<f32> {
    index.iter().flat_map(|&i| data[i * cols..(i + 1) * cols].to_vec()).collect()
}

#[test]
fn training_stops_early_restores_best_snapshots_and_learns_a_linear_system() {
    let mut dev = device(DeviceChoice::Cpu);
    let mut config = tiny_config(3, 2);
    config.hidden = vec![32, 32];
    config.weight_decays = vec![2.5e-5, 5e-5, 1e-4];
    config.batch = 64;
    config.spec.patience = 3;
    config.max_epochs = Some(150);
    let (inputs, targets) = linear_system(1500, 11);
    let mut model = EnsembleDynamics::new(&mut dev, "dyn", config.clone(), 5).unwrap();
    let report = model.train_on(&mut dev, &inputs, &targets).unwrap();
    assert_eq!((report.train_rows, report.holdout_index.len()), (1200, 300), "holdout min(int(0.2 N), 1000)");
    let last = report.epochs.last().unwrap();
    // Early stop (about 50 epochs here, well before the cap): the last `patience` epochs improved
    // nobody, and the one before them did.
    assert!(report.epochs.len() < 150, "ran to the epoch cap: no early stop");
    let tail = &report.epochs[report.epochs.len() - 3..];
    assert!(tail.iter().all(|e| e.improved.is_empty()), "stopped although an epoch of the last 3 improved");
    assert!(!report.epochs[report.epochs.len() - 4].improved.is_empty(), "ran past the patience");
    // Elites are the lowest best losses, and the restored weights reproduce them.
    let mut ranked: Vec<usize> = (0..3).collect();
    ranked.sort_by(|&a, &b| report.best_holdout[a].total_cmp(&report.best_holdout[b]));
    assert_eq!(report.elites, ranked[..2].to_vec());
    let hx = rows(&inputs, 5, &report.holdout_index);
    let hy = rows(&targets, 4, &report.holdout_index);
    let restored = model.holdout_mse(&mut dev, &hx, &hy).unwrap();
    for (m, (&r, &b)) in restored.iter().zip(&report.best_holdout).enumerate() {
        assert!((r - b).abs() <= 1e-6 * b.abs().max(1e-6), "member {m}: restored weights give {r}, best was {b}");
    }
    // Learned: holdout MSE far below the targets' variance (≈0.25 per output) and near the noise.
    assert!(
        report.best_holdout.iter().all(|&l| l < 2e-3),
        "best holdout {:?} (last epoch {last:?})",
        report.best_holdout
    );
    assert!(report.epochs[0].train_loss > last.train_loss, "train loss did not fall: {:?}", report.epochs);
    // Fresh data from the same system: the model generalises.
    let (fresh_x, fresh_y) = linear_system(400, 12);
    let fresh = model.holdout_mse(&mut dev, &fresh_x, &fresh_y).unwrap();
    assert!(fresh.iter().all(|&l| l < 3e-3), "MSE on fresh data {fresh:?}");
}

#[test]
fn termination_rules_follow_the_real_environments() {
    let mut hopper = vec![0.0f32; 11];
    hopper[0] = 1.25;
    assert!(!is_terminal(Task::Hopper, &hopper), "healthy hopper");
    let with = |base: &[f32], i: usize, v: f32| {
        let mut s = base.to_vec();
        s[i] = v;
        s
    };
    assert!(is_terminal(Task::Hopper, &with(&hopper, 0, 0.7)), "height 0.7 is not > 0.7");
    assert!(is_terminal(Task::Hopper, &with(&hopper, 1, 0.2)), "angle 0.2 is not < 0.2");
    assert!(is_terminal(Task::Hopper, &with(&hopper, 1, -0.25)));
    assert!(!is_terminal(Task::Hopper, &with(&hopper, 7, 99.0)));
    // The released code's one-sided check would keep this row alive (SPEC decision 1 fixes it).
    assert!(is_terminal(Task::Hopper, &with(&hopper, 7, -150.0)), "|x| < 100 must be two-sided");
    assert!(is_terminal(Task::Hopper, &with(&hopper, 4, f32::NAN)));
    assert!(is_terminal(Task::Hopper, &with(&hopper, 0, f32::INFINITY)));

    let mut walker = vec![0.0f32; 17];
    walker[0] = 1.25;
    assert!(!is_terminal(Task::Walker2d, &walker));
    assert!(is_terminal(Task::Walker2d, &with(&walker, 0, 2.0)));
    assert!(is_terminal(Task::Walker2d, &with(&walker, 1, -1.0)));
    assert!(is_terminal(Task::Walker2d, &with(&walker, 9, 100.0)));
    assert!(!is_terminal(Task::HalfCheetah, &[99.0; 17]));
    assert!(is_terminal(Task::HalfCheetah, &with(&[0.0; 17], 16, -100.0)));
    assert!(is_terminal(Task::HalfCheetah, &with(&[0.0; 17], 3, f32::NAN)));
    // InvertedPendulum ends at |angle| > 0.2 like the real environment (the released code never ends).
    assert!(!is_terminal(Task::InvertedPendulum, &[0.5, 0.2, 3.0, -3.0]));
    assert!(is_terminal(Task::InvertedPendulum, &[0.0, -0.21, 0.0, 0.0]));
    assert!(is_terminal(Task::InvertedPendulum, &[f32::NAN, 0.0, 0.0, 0.0]));
}

/// A hopper-shaped model predicting Δ = 0, r = 0 with std e^{−3} ≈ 0.05: output layer zeroed, so
/// the raw log-variance is 0 and soft-clamps to just below max_logvar −6.
fn still_hopper(dev: &mut Device) -> EnsembleDynamics {
    let mut c = tiny_config(11, 3);
    c.spec.max_logvar_init = -6.0;
    c.spec.rollout_chunk = 64;
    let model = EnsembleDynamics::new(dev, "dyn", c, 9).unwrap();
    let out = model.mlp.layers.last().unwrap();
    dev.write(out.weight.value, &vec![0.0; out.weight.len()]).unwrap();
    dev.write(out.bias.as_ref().unwrap().value, &vec![0.0; out.bias.as_ref().unwrap().len()]).unwrap();
    model
}

#[test]
fn rollouts_respect_horizon_and_drop_terminated_rows() {
    let mut dev = device(DeviceChoice::Cpu);
    let mut model = still_hopper(&mut dev);
    // Start states: healthy, and near the angle bound (angle 0.17 ends within a few 0.05 steps).
    let mut start = Vec::new();
    for k in 0..10 {
        let mut s = vec![0.0f32; 11];
        s[0] = 1.25;
        s[1] = if k % 2 == 0 { 0.0 } else { 0.17 };
        start.extend(s);
    }
    let mut actions = UniformActions::new(1, "test.actions", 3);
    let (t, stats) = model.rollout(&mut dev, Task::Hopper, &start, 150, 4, &mut actions).unwrap();
    assert!(stats.rows_per_step.len() <= 4 && stats.rows_per_step[0] == 150, "{stats:?}");
    assert_eq!(t.len(), stats.rows_per_step.iter().sum::<usize>());
    assert!(stats.terminated > 0 && stats.terminated < 150, "want a mix of terminations: {stats:?}");
    assert!(t.action.iter().all(|a| (-1.0..1.0).contains(a)), "uniform actions outside [-1, 1)");
    // Step by step: flags match the rule, and exactly the surviving next states start the next step.
    let mut offset = 0;
    for (k, &n) in stats.rows_per_step.iter().enumerate() {
        let mut survivors = Vec::new();
        for r in offset..offset + n {
            let next = &t.next_obs[r * 11..(r + 1) * 11];
            assert_eq!(t.terminated[r] == 1.0, is_terminal(Task::Hopper, next), "step {k} row {r}");
            assert!((next[0] - 1.25).abs() < 0.5, "next state far from a Δ≈0 model: {next:?}");
            if t.terminated[r] == 0.0 {
                survivors.extend_from_slice(next);
            }
        }
        offset += n;
        if let Some(&next_n) = stats.rows_per_step.get(k + 1) {
            assert_eq!(next_n, survivors.len() / 11, "step {k}: survivors vs next step's rows");
            assert_eq!(&t.obs[offset * 11..(offset + next_n) * 11], &survivors[..], "step {}: starts elsewhere", k + 1);
        }
    }
    // Every start state is one of the given ones.
    for row in t.obs[..150 * 11].chunks(11) {
        assert!(start.chunks(11).any(|s| s == row), "start state {row:?} not from the data");
    }
    // All start states fallen (height 0.5): one step, everything terminated.
    let fallen: Vec<f32> = (0..11).map(|i| if i == 0 { 0.5 } else { 0.0 }).collect();
    let (t, stats) = model.rollout(&mut dev, Task::Hopper, &fallen, 20, 5, &mut actions).unwrap();
    assert_eq!((stats.rows_per_step, stats.terminated, t.len()), (vec![20], 20, 20));
    assert!(t.terminated.iter().all(|&d| d == 1.0));
}

/// Each row's step comes from one elite, drawn uniformly: with member e predicting Δ = r =
/// 0.01·(e + 1) (and almost no noise), the steps show which member each row took; on both backends.
#[test]
fn imagination_steps_use_only_the_elites_each_row_one_of_them() {
    for choice in [DeviceChoice::Cpu, crate::wgpu_choice()] {
        let mut dev = device(choice);
        let mut c = tiny_config(4, 1);
        c.members = 7;
        c.elites = 3;
        c.spec.max_logvar_init = -30.0;
        c.spec.min_logvar_init = -40.0;
        let mut model = EnsembleDynamics::new(&mut dev, "dyn", c, 4).unwrap();
        let out = model.mlp.layers.last().unwrap();
        let (d, bias) = (5, out.bias.as_ref().unwrap());
        dev.write(out.weight.value, &vec![0.0; out.weight.len()]).unwrap();
        let heads: Vec<f32> = (0..7)
            .flat_map(|e| std::iter::repeat_n(0.01 * (e + 1) as f32, d).chain(std::iter::repeat_n(-50.0, d)))
            .collect();
        dev.write(bias.value, &heads).unwrap();
        let step_members = |model: &mut EnsembleDynamics, dev: &mut Device| -> Vec<usize> {
            let obs = vec![0.0f32; 4 * 100];
            let step = model.step(dev, Task::InvertedPendulum, &obs, &[0.0; 100]).unwrap();
            step.reward
                .iter()
                .zip(step.next_obs.chunks(4))
                .map(|(&r, next)| {
                    let e = (r / 0.01).round() as usize - 1;
                    assert!(next.iter().all(|&x| (x - r).abs() < 1e-5), "Δs {next:?} and r {r} from different members");
                    e
                })
                .collect()
        };
        for elites in [vec![5, 2, 6], vec![0, 3, 1]] {
            model.elites = elites.clone();
            let mut members = step_members(&mut model, &mut dev);
            members.sort();
            members.dedup();
            let mut want = elites.clone();
            want.sort();
            assert_eq!(members, want, "{choice:?}: 100 rows drew members {members:?} with elites {elites:?}");
        }
    }
}

fn trained_tiny(dev: &mut Device, seed: u64) -> EnsembleDynamics {
    let mut config = tiny_config(4, 1);
    config.max_epochs = Some(2);
    config.batch = 16;
    let mut s = HostStream::new(seed, "data");
    let inputs = uniform(&mut s, 60 * 5, -1.0, 1.0);
    let targets: Vec<f32> = inputs.chunks(5).flat_map(|x| [0.1 * x[0], 0.2 * x[4], -0.1 * x[2], 0.05, x[1]]).collect();
    let mut model = EnsembleDynamics::new(dev, "dyn", config, seed).unwrap();
    model.train_on(dev, &inputs, &targets).unwrap();
    model
}

#[test]
fn save_then_load_gives_identical_predictions_and_bad_files_name_file_and_tensor() {
    let dir = std::env::temp_dir().join(format!("relce-dynamics-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("dynamics.safetensors");
    let mut dev = device(DeviceChoice::Cpu);
    let mut model = trained_tiny(&mut dev, 21);
    model.save(&mut dev, &path).unwrap();
    // The same name and seed: rollout streams are named after the model.
    let mut loaded = EnsembleDynamics::load(&mut dev, "dyn", &path, 4, 1, 21).unwrap();
    assert_eq!(
        (&loaded.elites, &loaded.holdout_losses, &loaded.scaler),
        (&model.elites, &model.holdout_losses, &model.scaler)
    );
    assert_eq!(loaded.config, model.config);
    let obs: Vec<f32> = (0..4 * 40).map(|i| (i as f32 * 0.13).sin() * 0.1).collect();
    let act: Vec<f32> = (0..40).map(|i| (i as f32 * 0.7).cos()).collect();
    let a = model.step(&mut dev, Task::InvertedPendulum, &obs, &act).unwrap();
    let b = loaded.step(&mut dev, Task::InvertedPendulum, &obs, &act).unwrap();
    assert_eq!(a, b, "same weights, scaler, elites and seed must predict the same");
    assert!(!std::fs::read_dir(&dir).unwrap().any(|e| e.unwrap().file_name().to_string_lossy().starts_with(".tmp")));

    // Another task's dimensions: the error names the file and both shapes.
    let err =
        EnsembleDynamics::load(&mut dev, "bad", &path, 11, 3, 21).err().expect("hopper dims must not load").to_string();
    assert!(err.contains("dynamics.safetensors") && err.contains("obs_dim 4") && err.contains("obs_dim 11"), "{err}");

    // A file whose config says hidden [7, 10] while its tensors are [7, 9]: names the tensor.
    let bytes = std::fs::read(&path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let mut meta = header.metadata().clone().unwrap();
    let key = meta.keys().next().unwrap().clone();
    let json = meta[&key].replace("\"hidden\":[7,9]", "\"hidden\":[7,10]");
    assert_ne!(json, meta[&key], "metadata layout changed; update the test");
    meta.insert(key.clone(), json);
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = st.tensors();
    let tampered = dir.join("tampered.safetensors");
    std::fs::write(&tampered, safetensors::serialize(views, Some(meta.clone())).unwrap()).unwrap();
    let err = EnsembleDynamics::load(&mut dev, "bad", &tampered, 4, 1, 21)
        .err()
        .expect("wrong shapes must not load")
        .to_string();
    assert!(err.contains("tampered.safetensors") && err.contains("`l1.weight`") && err.contains("[3, 7, 10]"), "{err}");

    // A version-1 file (before the config types were split): one flat `config` object holding the
    // dimensions, the [dynamics] keys and the spec's fields, `max_epochs` null for no bound.
    let root: serde_json::Value = serde_json::from_str(&meta[&key].replace("[7,10]", "[7,9]")).unwrap();
    let mut flat = root["config"].as_object().unwrap().clone();
    flat.extend(root["spec"].as_object().unwrap().clone());
    flat.insert("obs_dim".into(), root["obs_dim"].clone());
    flat.insert("act_dim".into(), root["act_dim"].clone());
    assert_eq!(flat["max_epochs"], 2, "the tiny model trains at most 2 epochs; update the test");
    for (max_epochs, expected) in [(serde_json::json!(2), Some(2)), (serde_json::Value::Null, None)] {
        flat.insert("max_epochs".into(), max_epochs);
        let v1 = serde_json::json!({
            "format": "relce-gpu/dynamics/1",
            "config": flat,
            "elites": root["elites"],
            "holdout_losses": root["holdout_losses"],
        });
        meta.insert(key.clone(), v1.to_string());
        let old = dir.join("v1.safetensors");
        std::fs::write(&old, safetensors::serialize(st.tensors(), Some(meta.clone())).unwrap()).unwrap();
        let mut from_v1 = EnsembleDynamics::load(&mut dev, "dyn", &old, 4, 1, 21).unwrap();
        assert_eq!(from_v1.config, DynamicsConfig { max_epochs: expected, ..model.config.clone() });
        assert_eq!((&from_v1.elites, &from_v1.scaler), (&model.elites, &model.scaler));
        assert_eq!(
            from_v1.step(&mut dev, Task::InvertedPendulum, &obs, &act).unwrap(),
            a,
            "a version-1 file predicts the same"
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn training_epochs_agree_on_cpu_and_software() {
    let run = |choice: DeviceChoice| {
        let mut dev = device(choice);
        let model = trained_tiny(&mut dev, 30);
        let mut values: Vec<Vec<f32>> = model.mlp.params().map(|p| dev.read(p.value).unwrap()).collect();
        values.push(dev.read(model.max_logvar.value).unwrap());
        values.push(model.holdout_losses.clone());
        (values, model.elites)
    };
    let (cpu, cpu_elites) = run(DeviceChoice::Cpu);
    let (sw, sw_elites) = run(crate::wgpu_choice());
    for (k, (c, s)) in cpu.iter().zip(&sw).enumerate() {
        let worst = c.iter().zip(s).map(|(a, b)| (a - b).abs() / (1e-3 + a.abs())).fold(0.0f32, f32::max);
        assert!(worst < 1e-3, "tensor {k}: software differs from cpu by {worst:.2e} (relative)");
    }
    assert_eq!(cpu_elites, sw_elites);
}

#[test]
fn dynamics_benchmarks_run_at_small_shapes() {
    use relce_gpu::bench::steps::{dynamics_epoch, dynamics_rollout};
    let mut dev = device(DeviceChoice::Cpu);
    let epoch = dynamics_epoch(&mut dev, tiny_config(11, 3), 200).unwrap();
    assert_eq!((epoch.rows, epoch.steps), (200, 13), "160 training rows in batches of 13");
    let rollout = dynamics_rollout(&mut dev, tiny_config(11, 3), 100, 3).unwrap();
    assert_eq!((rollout.rows, rollout.steps), (100, 3), "a still model keeps every row for the horizon");
    assert!(epoch.seconds > 0.0 && rollout.seconds > 0.0);
}

#[test]
fn model_data_is_state_action_to_delta_and_reward() {
    use relce_gpu::algo::combo::dynamics::model_data;
    use relce_gpu::data::{Dataset, Transition};
    let mut data = Dataset::with_dims(None, 2, 1);
    for (s, a, r, s2) in [([1.0, 2.0], 0.5, 3.0, [1.5, 1.0]), ([0.0, -1.0], -0.5, -2.0, [0.25, -1.0])] {
        data.push(&Transition {
            observation: &s,
            action: &[a],
            reward: r,
            next_observation: &s2,
            terminal: false,
            timeout: false,
            qpos: None,
            qvel: None,
            action_log_prob: None,
        })
        .unwrap();
    }
    let (inputs, targets) = model_data(&data);
    assert_eq!(inputs, vec![1.0, 2.0, 0.5, 0.0, -1.0, -0.5]);
    assert_eq!(targets, vec![0.5, -1.0, 3.0, 0.25, 0.0, -2.0]);
}
