//! The simulated rig: one [`Plant`] per joint behind the [`Rig`] trait. Each
//! [`Rig::begin_cycle`] advances every plant by exactly one period, so the same code runs in
//! real time (the daemon's clock paces it) and on a virtual clock (`exod simulate`).

use crate::plant::{Plant, PlantTruth};
use crate::rig::{JointReading, Rig, RigFault};

/// Simulated joints on a shared period.
#[derive(Clone, Debug)]
pub struct SimRig {
    plants: Vec<Plant>,
    /// Written torques waiting to take effect, `delay + 1` per joint, oldest first.
    pending: Vec<Vec<f64>>,
    /// The target each joint's drive held over the period that just ended (quantised).
    applied: Vec<f64>,
    enabled: bool,
    period: f64,
}

impl SimRig {
    /// A rig of `plants`, advanced by `period` seconds per cycle. A torque written in cycle k
    /// takes effect `delay_periods` cycles later, as a CiA 402 drive in cyclic synchronous
    /// mode latches its target at the next SYNC.
    pub fn new(plants: Vec<Plant>, period: f64, delay_periods: usize) -> Self {
        let n = plants.len();
        Self { plants, pending: vec![vec![0.0; delay_periods + 1]; n], applied: vec![0.0; n], enabled: false, period }
    }

    /// The true state of joint `i` (for logging and scoring; a real rig has no such thing).
    pub fn truth(&self, i: usize) -> Option<PlantTruth> {
        let tau = self.applied(i);
        self.plants.get(i).map(|p| p.truth(tau))
    }

    /// The plant of joint `i`.
    pub fn plant(&self, i: usize) -> Option<&Plant> {
        self.plants.get(i)
    }

    /// The torque target joint `i`'s drive held over the period that just ended, N·m (what
    /// was written `delay` cycles before, on the drive's torque grid; 0 while disabled).
    pub fn applied(&self, i: usize) -> f64 {
        self.applied.get(i).copied().unwrap_or(0.0)
    }

    /// The torque joint `i`'s drive reports: its current loop's output now, on its torque
    /// grid (CiA 402 0x6077 in ‰ of the rated torque), N·m.
    pub fn reported(&self, i: usize) -> f64 {
        self.report(i).0
    }

    /// [`SimRig::reported`] and the same report as steps of the drive's torque grid (0 without
    /// a grid).
    fn report(&self, i: usize) -> (f64, i32) {
        self.plants.get(i).map_or((0.0, 0), |p| {
            let (tau, quantum) = (p.motor_torque(), p.params().drive.torque_quantum_nm);
            (quantise(tau, quantum), grid_steps(tau, quantum))
        })
    }
}

impl Rig for SimRig {
    fn joints(&self) -> usize {
        self.plants.len()
    }

    fn begin_cycle(&mut self) -> Result<(), RigFault> {
        for ((plant, queue), applied) in self.plants.iter_mut().zip(&mut self.pending).zip(&mut self.applied) {
            let tau = if self.enabled { quantise(queue[0], plant.params().drive.torque_quantum_nm) } else { 0.0 };
            plant.advance(tau, self.period);
            *applied = tau;
        }
        Ok(())
    }

    fn read(&mut self, readings: &mut [JointReading]) -> Result<(), RigFault> {
        for (i, (r, p)) in readings.iter_mut().zip(&self.plants).enumerate() {
            let (q, theta) = p.encoders();
            let (torque_actual, torque_steps) = self.report(i);
            *r = JointReading { q, theta, torque_actual, torque_steps, fresh: true };
        }
        Ok(())
    }

    fn write(&mut self, torque_nm: &[f64]) -> Result<(), RigFault> {
        for (queue, &t) in self.pending.iter_mut().zip(torque_nm) {
            queue.rotate_left(1);
            if let Some(last) = queue.last_mut() {
                *last = if t.is_finite() { t } else { 0.0 };
            }
        }
        Ok(())
    }

    fn set_enabled(&mut self, enabled: bool) -> Result<(), RigFault> {
        if !enabled {
            // A disabled drive forgets its targets: nothing queued acts after re-enabling.
            self.pending.iter_mut().for_each(|q| q.fill(0.0));
        }
        self.enabled = enabled;
        Ok(())
    }

    fn is_enabled(&self) -> bool {
        self.enabled
    }

    fn reset_fault(&mut self) -> Result<(), RigFault> {
        Ok(())
    }
}

/// `x` on a grid of `quantum` (rounded to the nearest step; a zero quantum leaves it alone).
fn quantise(x: f64, quantum: f64) -> f64 {
    if quantum > 0.0 {
        on_grid(grid_steps(x, quantum), quantum)
    } else {
        x
    }
}

/// The step of a grid of `quantum` nearest to `x` (0 without a grid).
fn grid_steps(x: f64, quantum: f64) -> i32 {
    if quantum > 0.0 {
        (x / quantum).round() as i32
    } else {
        0
    }
}

/// The torque of `steps` on a grid of `quantum`: what the simulated drive reports for them,
/// bit for bit (`exod replay` rebuilds the reported torque from the logged steps with it).
pub fn on_grid(steps: i32, quantum: f64) -> f64 {
    f64::from(steps) * quantum
}
