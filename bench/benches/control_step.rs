//! The control step in isolation (divan).
//!
//! - `step::{sosmcc, pd, smc}`: one joint's `JointController::step` (SOSMCC: both
//!   finite-time observers, the surface with the unmatched estimate, super-twisting; and the
//!   two baselines), replaying 4 s of the paper's trajectory recorded in closed loop, so the
//!   law runs on realistic values.
//! - `reference::libm_pow`: one `libm::pow`, the yardstick measured in the same run.
//! - `cycle::sim_rig(joints)`: one whole `ControlLoop::cycle` of exod (simulated rig: RK4
//!   plant per joint, sensor checks, every joint's law, limits, the state sample), the
//!   isolated counterpart of the loop's `compute_ns` in `exod run --stats-json`.
//!
//! `cargo bench -p exo-bench --bench control_step`; `exo-bench step` parses this output.

use divan::{black_box, Bencher};
use exo_bench::trace::{joint_controller, record, Replay};
use exo_control::ControllerKind;
use exo_daemon::config::Config;

fn main() {
    divan::main();
}

const TRACE_CYCLES: usize = 4000;

fn replay(kind: ControllerKind) -> Replay {
    let config = Config::default_config();
    Replay::new(joint_controller(&config, kind), record(&config, kind, TRACE_CYCLES))
}

mod step {
    use super::*;

    /// SOSMCC: observers (eqs. 8, 9), surface (eq. 11), super-twisting (eqs. 10, 13).
    #[divan::bench]
    fn sosmcc(bencher: Bencher) {
        let mut r = replay(ControllerKind::Sosmcc);
        bencher.bench_local(|| black_box(r.step()));
    }

    /// Cascade PD baseline.
    #[divan::bench]
    fn pd(bencher: Bencher) {
        let mut r = replay(ControllerKind::Pd);
        bencher.bench_local(|| black_box(r.step()));
    }

    /// Conventional SMC baseline.
    #[divan::bench]
    fn smc(bencher: Bencher) {
        let mut r = replay(ControllerKind::Smc);
        bencher.bench_local(|| black_box(r.step()));
    }
}

mod reference {
    use super::*;

    /// The in-run yardstick: one `libm::pow` with the observers' kind of exponent (1 + γ,
    /// γ = −0.02), on a varying base; the step's cost in these units hardly depends on the
    /// machine's speed or load.
    #[divan::bench]
    fn libm_pow(bencher: Bencher) {
        let bases: Vec<f64> = (0..1024).map(|i| 1e-4 + i as f64 * 1.7e-3).collect();
        let mut i = 0usize;
        bencher.bench_local(|| {
            i = (i + 1) & 1023;
            black_box(libm::pow(black_box(bases[i]), black_box(0.98)))
        });
    }
}

mod cycle {
    use super::*;
    use exo_daemon::control_loop::{origin_bytes, ControlLoop, EventSink, RtCommand, RtRequest, Sender};
    use exo_drivers::plant::{LoadParams, Plant};
    use exo_drivers::sim::SimRig;
    use exo_ipc_types::{Event, StateSample};

    struct Discard;
    impl EventSink for Discard {
        fn emit(&mut self, _: Event) -> bool {
            true
        }
    }

    fn config(joints: usize) -> Config {
        let base = include_str!("../../config/exod.toml");
        let edit = exo_bench::exod::ConfigEdit { joints: Some(joints), ..Default::default() };
        let text = exo_bench::exod::edited_config(base, &edit).expect("the shipped config can be edited");
        Config::parse(&text, "bench.toml").expect("the edited config is valid")
    }

    /// One `ControlLoop::cycle` on the simulated rig with `joints` identical joints.
    #[divan::bench(args = [1, 2, 4, 6])]
    fn sim_rig(bencher: Bencher, joints: usize) {
        let c = config(joints);
        let dt = c.control_loop.period_s;
        let plants = c.joints.iter().map(|_| Plant::new(c.plant, LoadParams::default(), 0.0)).collect();
        let rig = SimRig::new(plants, dt, c.plant.actuation_delay_periods as usize);
        let mut lp = ControlLoop::new(rig, &c);
        let mut sink = Discard;
        for command in [RtCommand::Enable, RtCommand::StartTrajectory] {
            let _ =
                lp.apply(&RtRequest { id: 0, command, origin: origin_bytes("bench"), sender: Sender::EXOD }, &mut sink);
        }
        let mut sample = StateSample::new();
        let period_ns = (dt * 1e9).round() as u64;
        let mut now = 0u64;
        bencher.bench_local(|| {
            now += period_ns;
            lp.cycle(now, &mut sink, &mut sample);
            black_box(&sample);
        });
    }
}
