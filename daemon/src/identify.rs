//! `exod identify`: eq. 1's parameters from a logged identification experiment
//! (docs/identify.md), by linear least squares (nalgebra's SVD) on zero-phase filtered encoder
//! data.
//!
//! ```text
//! J θ̈ + B θ̇ + K (θ − q) + F_c tanh(θ̇/v_s) + c_m = τ_m  (motor side of eq. 1)
//! M q̈ + m g l_c sin q                      = K (θ − q) + c_m  (link side of eq. 1)
//! ```
//! τ_m is the torque the drive delivers, rebuilt from the logged torque command through the
//! configured actuator model ([joint.actuator]: the latch delay, the torque grid, the current
//! loop's lag); c_m is a constant offset: the cable's backlash shifts the spring's zero by half
//! its slack, the same shift on both sides. The motor side gives J,
//! B, K and F_c; with that K the link side gives M and m g l_c.
//!
//! The motor side is fitted in the form the readings hold exactly: the central second
//! difference of θ is the mean of θ̈ over the two periods around the reading, weighted by a
//! triangle, so τ_m and the friction enter with the same weights ([`hat_mean`]). Both change
//! inside a period (τ_m follows each latched target through the current loop's lag; the
//! friction switches when the motor reverses and takes any value in ±F_c while it sticks), and
//! a value at the reading instead of the weighted mean biased J by +4 % (τ_m) and −3 % (the
//! friction, even with the true speed): docs/identify.md.

use exo_control::model::ActuatorModel;
use nalgebra::{DMatrix, DVector};

/// Cut-off of the zero-phase low-pass applied to every motor-side signal before
/// differentiation, Hz: well above the chirp's 40 Hz, so that the band the experiment excites
/// passes nearly unattenuated (what it does attenuate, it attenuates alike in every column),
/// below where the motor encoder's count steps dominate the second derivative.
pub const FILTER_CUTOFF_HZ: f64 = 100.0;

/// Cut-off of the link side's zero-phase low-pass, Hz: the link's motion under the chirp
/// lies below it (its mode near 2–5 Hz), and the joint encoder's coarser counts, differentiated
/// twice, would swamp q̈ above it.
pub const LINK_CUTOFF_HZ: f64 = 15.0;

/// Cut-off of the filter on θ whose speed starts the friction's simulation inside each period
/// ([`friction_means`]) and decides its sign in the first fit, Hz: the speed of θ filtered at
/// [`FILTER_CUTOFF_HZ`] crosses zero late where the motor reverses fast; the motor encoder's
/// counts allow this much.
pub const SPEED_CUTOFF_HZ: f64 = 200.0;

/// Samples dropped at each end of the experiment: the filter's start-up transients.
pub const EDGE_SAMPLES: usize = 200;

/// Steps per control period of the motor side's simulation that gives the friction inside a
/// period ([`friction_means`]): the friction's slope F_c / v_s against J is a ~0.15 ms time
/// constant on the shipped rig, and RK4 needs steps well below it.
pub const FRICTION_STEPS: usize = 20;

/// Fits of the motor side after the first: each takes the friction inside the periods from
/// the previous fit's parameters. J moved +1.6 %, +0.7 %, +0.5 % from the truth on the
/// simulated rig's default plant after one, two, three; a fourth changes it by < 0.1 %.
pub const FRICTION_PASSES: usize = 3;

/// One joint's logged experiment: contiguous cycles at the control period.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Series {
    /// Control period, s.
    pub dt: f64,
    /// Joint angle q per cycle, rad.
    pub q: Vec<f64>,
    /// Motor angle θ per cycle, rad.
    pub theta: Vec<f64>,
    /// Torque command per cycle, N·m.
    pub torque_command: Vec<f64>,
}

/// A parameter's estimate.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Estimate {
    /// The value, SI.
    pub value: f64,
    /// Its standard error (from the residual's variance and the regressors), SI.
    pub std_err: f64,
}

/// What identification found.
#[derive(Clone, Debug, PartialEq)]
pub struct Identified {
    /// Motor inertia J, kg·m².
    pub j: Estimate,
    /// Motor damping B, N·m·s/rad.
    pub b: Estimate,
    /// Spring stiffness K, N·m/rad.
    pub k: Estimate,
    /// Cable Coulomb level F_c, N·m.
    pub coulomb: Estimate,
    /// Link inertia M, kg·m².
    pub m: Estimate,
    /// Gravity torque m g l_c, N·m.
    pub mgl: Estimate,
    /// RMS residual of the motor side, N·m.
    pub rms_motor: f64,
    /// RMS residual of the link side, N·m.
    pub rms_link: f64,
    /// Samples each regression used.
    pub samples: usize,
}

impl Identified {
    /// Every parameter by its name in the JSON output.
    pub fn parameters(&self) -> [(&'static str, Estimate); 6] {
        [("J", self.j), ("B", self.b), ("K", self.k), ("M", self.m), ("m_g_lc", self.mgl), ("coulomb", self.coulomb)]
    }

    /// RMS residual over both sides, N·m.
    pub fn rms_residual(&self) -> f64 {
        ((self.rms_motor * self.rms_motor + self.rms_link * self.rms_link) / 2.0).sqrt()
    }
}

/// Why a fit could not be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IdentifyError {
    /// Too few samples for the filter edges and the regressors.
    #[error("{0} excited samples: the fit needs at least {min}", min = 2 * EDGE_SAMPLES + 100)]
    TooShort(usize),
    /// The regressors do not determine the parameters (no excitation, a constant signal).
    #[error("the {0} regressors are degenerate (not excited): the parameters are not determined")]
    Degenerate(&'static str),
    /// A non-finite value in the data.
    #[error("the data hold a non-finite value")]
    NonFinite,
}

/// The torque the drive delivers, from the commands written: a command written in cycle k is
/// latched `delay_periods` cycles later, on the drive's torque grid, and held over the period,
/// while the current loop follows it as a first-order lag (exactly: x(s) = u + (x₀ − u)·e^(−s/T)
/// over the period). Returns, per cycle, (the delivered torque at the reading, the target held
/// over the period that ends there). The first `delay_periods` cycles see the torque before the
/// log began: taken as the first command.
pub fn delivered_torque(command: &[f64], a: &ActuatorModel, dt: f64) -> Vec<(f64, f64)> {
    let d = a.delay_periods as usize;
    let grid = |x: f64| if a.torque_quantum > 0.0 { (x / a.torque_quantum).round() * a.torque_quantum } else { x };
    let decay = if a.torque_lag > 0.0 { (-dt / a.torque_lag).exp() } else { 0.0 };
    let first = command.first().copied().unwrap_or(0.0);
    let mut x = grid(first);
    (0..command.len())
        .map(|k| {
            // Held over the period ending at reading k: written in cycle k − 1 − d (d = 0:
            // the previous cycle's command acts over this period).
            let u = grid(if k > d { command[k - 1 - d] } else { first });
            x = u + (x - u) * decay;
            (x, u)
        })
        .collect()
}

/// Each reading's triangle-weighted mean of `x(t)` over the two periods around it (weight
/// 1 − |t − t_k|/dt): the weights with which the central second difference
/// (θ_{k+1} − 2θ_k + θ_{k−1})/dt² averages θ̈. `x(k, s)` is the signal `s` seconds into the
/// period that ends at reading k; `steps` points per period (trapezoids). The first and the
/// last reading keep their value at the reading.
fn hat_mean(n: usize, steps: usize, x: impl Fn(usize, f64) -> f64, dt: f64) -> Vec<f64> {
    let h = dt / steps as f64;
    (0..n)
        .map(|k| {
            if k == 0 {
                return x(1, 0.0);
            }
            if k + 1 >= n {
                return x(k, dt);
            }
            let mut sum = 0.0;
            for i in 0..=2 * steps {
                let (w, v) = if i <= steps {
                    (i as f64 / steps as f64, x(k, i as f64 * h))
                } else {
                    ((2 * steps - i) as f64 / steps as f64, x(k + 1, (i - steps) as f64 * h))
                };
                let trapezoid = if i == 0 || i == 2 * steps { 0.5 } else { 1.0 };
                sum += trapezoid * w * v;
            }
            sum / steps as f64
        })
        .collect()
}

/// The delivered torque (from [`delivered_torque`]'s readings) `s` seconds into the period
/// that ends at reading k: the current loop's lag from the torque at reading k − 1 towards the
/// target held over the period.
fn torque_inside(d: &[(f64, f64)], lag: f64, k: usize, s: f64) -> f64 {
    let (x0, u) = (d[k - 1].0, d[k].1);
    if lag > 0.0 {
        u + (x0 - u) * (-s / lag).exp()
    } else {
        u
    }
}

/// The motor side's parameters in the order the motor-side regression fits them.
#[derive(Clone, Copy, Debug)]
struct MotorModel {
    j: f64,
    b: f64,
    k: f64,
    coulomb: f64,
    offset: f64,
}

/// The friction's shape tanh(θ̇/v_s) as [`hat_mean`] weighs it around each reading, with θ̇
/// inside the periods simulated: the motor side of eq. 1 with the parameters `m`, from the
/// reading before (θ as read, θ̇ from `speed`), under `torque(k, s)` (the delivered torque
/// `s` seconds into the period ending at reading k) and q interpolated linearly. The friction's own slope relaxes the start's speed error
/// within a fraction of a millisecond near a reversal, where it matters; the simulation then
/// sticks and slips as the motor does between the readings.
fn friction_means(
    theta: &[f64],
    q: &[f64],
    speed: &[f64],
    torque: impl Fn(usize, f64) -> f64,
    dt: f64,
    m: MotorModel,
    v_s: f64,
) -> Vec<f64> {
    let n = theta.len();
    let h = dt / FRICTION_STEPS as f64;
    let shape = |w: f64| (w / v_s).tanh();
    (0..n)
        .map(|k| {
            if k == 0 || k + 1 >= n {
                return shape(speed[k]);
            }
            // t from reading k − 1, over two periods.
            let accel = |t: f64, th: f64, w: f64| {
                let (end, s) = if t < dt { (k, t) } else { (k + 1, t - dt) };
                let qt = q[end - 1] + (q[end] - q[end - 1]) * s / dt;
                (torque(end, s) - m.b * w - m.k * (th - qt) - m.offset - m.coulomb * shape(w)) / m.j
            };
            let (mut th, mut w) = (theta[k - 1], speed[k - 1]);
            let mut sum = 0.0;
            for i in 0..=2 * FRICTION_STEPS {
                let weight = 1.0 - (i as f64 / FRICTION_STEPS as f64 - 1.0).abs();
                let trapezoid = if i == 0 || i == 2 * FRICTION_STEPS { 0.5 } else { 1.0 };
                sum += trapezoid * weight * shape(w);
                let t = i as f64 * h;
                let k1 = (w, accel(t, th, w));
                let k2 = (w + 0.5 * h * k1.1, accel(t + 0.5 * h, th + 0.5 * h * k1.0, w + 0.5 * h * k1.1));
                let k3 = (w + 0.5 * h * k2.1, accel(t + 0.5 * h, th + 0.5 * h * k2.0, w + 0.5 * h * k2.1));
                let k4 = (w + h * k3.1, accel(t + h, th + h * k3.0, w + h * k3.1));
                th += h / 6.0 * (k1.0 + 2.0 * k2.0 + 2.0 * k3.0 + k4.0);
                w += h / 6.0 * (k1.1 + 2.0 * k2.1 + 2.0 * k3.1 + k4.1);
            }
            sum / FRICTION_STEPS as f64
        })
        .collect()
}

/// The second-order Butterworth low-pass at `cutoff_hz` run forwards, then backwards over
/// `x` (zero phase: no lag between the signals and their derivatives; the magnitude response
/// squared, −6 dB at the cut-off). Each pass starts at rest on its first sample.
pub fn zero_phase_lowpass(x: &[f64], cutoff_hz: f64, dt: f64) -> Vec<f64> {
    // Bilinear transform with pre-warping of the analogue prototype s² + √2 s + 1.
    let k = (core::f64::consts::PI * cutoff_hz * dt).tan();
    let norm = 1.0 / (1.0 + core::f64::consts::SQRT_2 * k + k * k);
    let b0 = k * k * norm;
    let (b1, b2) = (2.0 * b0, b0);
    let a1 = 2.0 * (k * k - 1.0) * norm;
    let a2 = (1.0 - core::f64::consts::SQRT_2 * k + k * k) * norm;
    let pass = |input: &mut dyn Iterator<Item = f64>| -> Vec<f64> {
        let mut out = Vec::with_capacity(x.len());
        let (mut x1, mut x2, mut y1, mut y2) = (f64::NAN, 0.0, 0.0, 0.0);
        for v in input {
            if x1.is_nan() {
                (x1, x2, y1, y2) = (v, v, v, v);
            }
            let y = b0 * v + b1 * x1 + b2 * x2 - a1 * y1 - a2 * y2;
            (x2, x1, y2, y1) = (x1, v, y1, y);
            out.push(y);
        }
        out
    };
    let forward = pass(&mut x.iter().copied());
    let mut back = pass(&mut forward.iter().rev().copied());
    back.reverse();
    back
}

/// Central differences (zero phase): the first and second derivative of `x` at each interior
/// sample (the ends copy their neighbour's).
fn derivatives(x: &[f64], dt: f64) -> (Vec<f64>, Vec<f64>) {
    let n = x.len();
    let mut d1 = vec![0.0; n];
    let mut d2 = vec![0.0; n];
    for k in 1..n.saturating_sub(1) {
        d1[k] = (x[k + 1] - x[k - 1]) / (2.0 * dt);
        d2[k] = (x[k + 1] - 2.0 * x[k] + x[k - 1]) / (dt * dt);
    }
    if n >= 3 {
        (d1[0], d2[0], d1[n - 1], d2[n - 1]) = (d1[1], d2[1], d1[n - 2], d2[n - 2]);
    }
    (d1, d2)
}

/// Least squares y ≈ A p by SVD (columns scaled to unit norm first, so that inertias of
/// 1e-3 and stiffnesses of 1e2 are conditioned alike): the parameters, their standard errors
/// (σ² (AᵀA)⁻¹ with σ² = RSS/(n − p)) and the RMS residual.
pub fn least_squares(
    a: DMatrix<f64>,
    y: DVector<f64>,
    what: &'static str,
) -> Result<(Vec<Estimate>, f64), IdentifyError> {
    let (n, p) = a.shape();
    let scale: Vec<f64> = (0..p).map(|c| a.column(c).norm()).collect();
    if scale.iter().any(|s| !(*s > 0.0 && s.is_finite())) {
        return Err(IdentifyError::Degenerate(what));
    }
    let mut scaled = a;
    for (c, s) in scale.iter().enumerate() {
        scaled.column_mut(c).scale_mut(1.0 / s);
    }
    let svd = scaled.clone().svd(true, true);
    let (smax, smin) = (svd.singular_values.max(), svd.singular_values.min());
    if smin.is_nan() || smin <= 1e-9 * smax {
        return Err(IdentifyError::Degenerate(what));
    }
    let x = svd.solve(&y, 0.0).map_err(|_| IdentifyError::Degenerate(what))?;
    let residual = &y - &scaled * &x;
    let rss = residual.norm_squared();
    let sigma2 = rss / (n - p) as f64;
    let v_t = svd.v_t.as_ref().ok_or(IdentifyError::Degenerate(what))?;
    let estimates = (0..p)
        .map(|c| {
            // (AᵀA)⁻¹ = V Σ⁻² Vᵀ: its diagonal entry c is Σ_i V[c,i]² / σ_i².
            let var: f64 = (0..p).map(|i| (v_t[(i, c)] / svd.singular_values[i]).powi(2)).sum();
            Estimate { value: x[c] / scale[c], std_err: (sigma2 * var).sqrt() / scale[c] }
        })
        .collect();
    Ok((estimates, (rss / n as f64).sqrt()))
}

/// Fit eq. 1 to `s` (the cycles the experiment drove), the drive described by `actuator`, the
/// cable's Coulomb friction smoothed as F_c·tanh(θ̇ / `friction_smoothing`) (rad/s; not
/// fitted: the model is not linear in it).
pub fn fit(s: &Series, actuator: &ActuatorModel, friction_smoothing: f64) -> Result<Identified, IdentifyError> {
    let n = s.q.len().min(s.theta.len()).min(s.torque_command.len());
    if n < 2 * EDGE_SAMPLES + 100 {
        return Err(IdentifyError::TooShort(n));
    }
    let all = s.q[..n].iter().chain(&s.theta[..n]).chain(&s.torque_command[..n]);
    if !all.into_iter().all(|v| v.is_finite()) || !s.dt.is_finite() || s.dt <= 0.0 {
        return Err(IdentifyError::NonFinite);
    }
    let dt = s.dt;
    let (q_raw, theta_raw) = (&s.q[..n], &s.theta[..n]);
    let range = EDGE_SAMPLES..n - EDGE_SAMPLES;
    let rows = range.len();
    // Motor side, every column filtered alike at FILTER_CUTOFF_HZ: what the filter attenuates
    // it attenuates in the whole equation. τ_m and the friction are the means the second
    // difference of θ sees (hat_mean); θ̇ and θ − q change little inside a period.
    let lp = |x: &[f64]| zero_phase_lowpass(x, FILTER_CUTOFF_HZ, dt);
    let delivered = delivered_torque(&s.torque_command[..n], actuator, dt);
    let lag = actuator.torque_lag;
    let tau = lp(&hat_mean(n, FRICTION_STEPS, |k, s| torque_inside(&delivered, lag, k, s), dt));
    let theta = lp(theta_raw);
    let (dtheta, ddtheta) = derivatives(&theta, dt);
    let deflection = lp(&theta_raw.iter().zip(q_raw).map(|(t, q)| t - q).collect::<Vec<_>>());
    let v_s = if friction_smoothing > 0.0 { friction_smoothing } else { f64::MIN_POSITIVE };
    let (speed, _) = derivatives(&zero_phase_lowpass(theta_raw, SPEED_CUTOFF_HZ, dt), dt);
    let solve = |friction_shape: &[f64]| {
        let friction = lp(friction_shape);
        let motor = DMatrix::from_fn(rows, 5, |r, c| {
            let k = range.start + r;
            [ddtheta[k], dtheta[k], deflection[k], friction[k], 1.0][c]
        });
        let y = DVector::from_fn(rows, |r, _| tau[range.start + r]);
        least_squares(motor, y, "motor-side")
    };
    // The first fit takes the friction's shape at the readings' speed; each further one the
    // friction inside the periods, simulated with the fit before.
    let (mut pm, mut rms_motor) = solve(&speed.iter().map(|v| (v / v_s).tanh()).collect::<Vec<_>>())?;
    for _ in 0..FRICTION_PASSES {
        let m =
            MotorModel { j: pm[0].value, b: pm[1].value, k: pm[2].value, coulomb: pm[3].value, offset: pm[4].value };
        if !(m.j > 0.0 && m.j.is_finite()) {
            return Err(IdentifyError::Degenerate("motor-side"));
        }
        (pm, rms_motor) =
            solve(&friction_means(theta_raw, q_raw, &speed, |k, s| torque_inside(&delivered, lag, k, s), dt, m, v_s))?;
    }
    let stiffness = pm[2].value;
    // Link side at LINK_CUTOFF_HZ: the joint encoder's counts are 8x coarser than the motor's,
    // and their steps, differentiated twice, would swamp q̈ above the link's own band.
    let lp = |x: &[f64]| zero_phase_lowpass(x, LINK_CUTOFF_HZ, dt);
    let q = lp(q_raw);
    let (_, ddq) = derivatives(&q, dt);
    // The spring's torque K (θ − q) + c_m: the motor side's offset is where the cable's slack
    // puts the spring's zero, and the link side takes it from there (a constant of its own
    // would be nearly collinear with sin q over the few degrees the knee moves).
    let offset = pm[4].value;
    let spring = lp(&theta_raw.iter().zip(q_raw).map(|(t, q)| stiffness * (t - q) + offset).collect::<Vec<_>>());
    let gravity = lp(&q.iter().map(|q| q.sin()).collect::<Vec<_>>());
    let link = DMatrix::from_fn(rows, 2, |r, c| {
        let k = range.start + r;
        [ddq[k], gravity[k]][c]
    });
    let y = DVector::from_fn(rows, |r, _| spring[range.start + r]);
    let (pl, rms_link) = least_squares(link, y, "link-side")?;
    Ok(Identified {
        j: pm[0],
        b: pm[1],
        k: pm[2],
        coulomb: pm[3],
        m: pl[0],
        mgl: pl[1],
        rms_motor,
        rms_link,
        samples: rows,
    })
}

/// The experiment of joint `joint` in a log's state samples: the longest run of consecutive
/// cycles flagged [`exo_ipc_types::JOINT_FLAG_EXCITED`] (a gap in the log ends a run), at period
/// `dt`; also the first cycle of the run.
pub fn excited_series(states: &[exo_client_common::json::StateJson], joint: usize, dt: f64) -> (Series, u64) {
    let mut best: (usize, usize) = (0, 0);
    let mut start = None;
    let excited =
        |i: usize| states[i].joints.get(joint).is_some_and(|j| j.flags & exo_ipc_types::JOINT_FLAG_EXCITED != 0);
    for i in 0..=states.len() {
        let continues =
            i < states.len() && excited(i) && start.is_some_and(|_| states[i].cycle == states[i - 1].cycle + 1);
        match (start, continues) {
            (Some(_), true) => {}
            (s, _) => {
                if let Some(s) = s {
                    if i - s > best.1 - best.0 {
                        best = (s, i);
                    }
                }
                start = (i < states.len() && excited(i)).then_some(i);
            }
        }
    }
    let run = &states[best.0..best.1];
    let pick = |f: fn(&exo_client_common::json::JointJson) -> f64| run.iter().map(|s| f(&s.joints[joint])).collect();
    let series =
        Series { dt, q: pick(|j| j.q.0), theta: pick(|j| j.theta.0), torque_command: pick(|j| j.torque_command.0) };
    (series, run.first().map_or(0, |s| s.cycle))
}

/// The `[joint.model]` section (and the plant's values) for what was identified, as TOML.
pub fn model_toml(id: &Identified, source: &str) -> String {
    let e = |x: &Estimate| format!("{:.6e}", x.value);
    format!(
        "# exod identify {source}: eq. 1 fitted by least squares (docs/identify.md); each value ± its
         # standard error. Copy [joint.model] into the joint's section of exod's config.
         [joint.model]
         motor_inertia = {j} # ± {je:.1e} kg·m²
         stiffness = {k} # ± {ke:.1e} N·m/rad
         link_inertia = {m} # ± {me:.1e} kg·m², with whatever load the shank carried
         motor_damping = {b} # ± {be:.1e} N·m·s/rad
         
         # The plant's values (the simulated knee's [plant]): the shank's m g l_c = {mgl} N·m
         # (± {mgle:.1e}) and M fix [plant.link] only with its mass; the cable's Coulomb level
         # 2 F r μ κ = {fc} N·m (± {fce:.1e}).
         [plant.motor]
         inertia = {j}
         damping = {b}
         
         [plant.spring]
         stiffness = {k}
",
        j = e(&id.j),
        je = id.j.std_err,
        k = e(&id.k),
        ke = id.k.std_err,
        m = e(&id.m),
        me = id.m.std_err,
        b = e(&id.b),
        be = id.b.std_err,
        mgl = e(&id.mgl),
        mgle = id.mgl.std_err,
        fc = e(&id.coulomb),
        fce = id.coulomb.std_err,
    )
    .lines()
    .map(str::trim_start)
    .collect::<Vec<_>>()
    .join("\n")
        + "\n"
}

/// The JSON report: `{"parameters": {"J": {"value": v, "std_err": e}, ...}, "rms_residual": r,
/// "samples": n}`.
pub fn json(id: &Identified) -> serde_json::Value {
    let parameters: serde_json::Map<String, serde_json::Value> = id
        .parameters()
        .iter()
        .map(|(name, e)| ((*name).to_owned(), serde_json::json!({"value": e.value, "std_err": e.std_err})))
        .collect();
    serde_json::json!({"parameters": parameters, "rms_residual": id.rms_residual(), "samples": id.samples})
}

/// Joint `joint` of `config` with the identified model: validated as exod validates its
/// config (every law's gains against the new model: bounds and stability), `Err((key,
/// problem))` if exod would refuse it.
pub fn apply_model(
    config: &crate::config::Config,
    joint: usize,
    id: &Identified,
) -> Result<crate::config::JointConfig, (String, String)> {
    let mut j = config.joints.get(joint).cloned().ok_or_else(|| ("joint".to_owned(), "no such joint".to_owned()))?;
    j.model.motor_inertia = id.j.value;
    j.model.stiffness = id.k.value;
    j.model.link_inertia = id.m.value;
    j.model.motor_damping = id.b.value;
    j.validate(config.control_loop.control_dt()).map(|()| j)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The zero-phase filter passes a slow sine with neither lag nor gain change, and halves
    /// (−6 dB) one at its cut-off.
    #[test]
    fn the_filter_has_zero_phase_and_its_documented_cut_off() {
        let dt = 1e-3;
        let sine = |f: f64| (0..4000).map(|k| (core::f64::consts::TAU * f * k as f64 * dt).sin()).collect::<Vec<_>>();
        let slow = sine(2.0);
        let out = zero_phase_lowpass(&slow, FILTER_CUTOFF_HZ, dt);
        let worst = (1000..3000).map(|k| (out[k] - slow[k]).abs()).fold(0.0, f64::max);
        assert!(worst < 1e-3, "{worst}");
        // The gain as the RMS ratio (a 100 Hz sine has 10 samples a period: its peak is missed).
        let rms = |x: &[f64]| (x[1000..3000].iter().map(|v| v * v).sum::<f64>() / 2000.0).sqrt();
        let input = sine(FILTER_CUTOFF_HZ);
        let gain = rms(&zero_phase_lowpass(&input, FILTER_CUTOFF_HZ, dt)) / rms(&input);
        assert!((gain - 0.5).abs() < 0.01, "{gain}");
    }

    /// The central second difference of θ is θ̈'s triangle-weighted mean over the two periods
    /// around the reading: the weights hat_mean gives τ_m and the friction (a 40 Hz sine, where
    /// the second difference is 0.5 % below θ̈ at the reading).
    #[test]
    fn the_second_difference_is_the_hat_mean_of_the_acceleration() {
        let (dt, w) = (1e-3, core::f64::consts::TAU * 40.0);
        let theta = |t: f64| (w * t).sin();
        let n = 50;
        let mean = hat_mean(n, FRICTION_STEPS, |k, s| -w * w * theta((k as f64 - 1.0) * dt + s), dt);
        for (k, m) in mean.iter().enumerate().take(n - 1).skip(1) {
            let t = k as f64 * dt;
            let second = (theta(t + dt) - 2.0 * theta(t) + theta(t - dt)) / (dt * dt);
            assert!((m - second).abs() < 5e-4 * w * w, "{k}: {m} vs {second}");
        }
        let at_reading = (1..n - 1).map(|k| (mean[k] + w * w * theta(k as f64 * dt)).abs()).fold(0.0, f64::max);
        assert!(at_reading > 3e-3 * w * w, "the mean differs from the value at the reading: {at_reading}");
    }

    /// The delivered torque is the command `delay + 1` cycles back through the lag: a step
    /// written at cycle 10 shows from reading 12 (delay 1) and reaches 1 − e^(−dt/T) there.
    #[test]
    fn delivered_torque_is_latched_gridded_and_lagged() {
        let a = ActuatorModel { delay_periods: 1, torque_quantum: 0.1, torque_lag: 0.5e-3 };
        let cmd: Vec<f64> = (0..20).map(|k| if k >= 10 { 1.04 } else { 0.0 }).collect();
        let t: Vec<f64> = delivered_torque(&cmd, &a, 1e-3).iter().map(|d| d.0).collect();
        assert_eq!(t[11], 0.0);
        assert!((t[12] - (1.0 - (-2.0f64).exp())).abs() < 1e-12, "{}", t[12]);
        assert!((t[19] - 1.0).abs() < 1e-5, "{}", t[19]);
    }
}
