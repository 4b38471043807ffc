//! The super-twisting law (eq. 10) and the surface (eq. 11) on their own.

use exo_control::gains::k1_lower_bound;
use exo_control::super_twisting::{SuperTwisting, SuperTwistingGains};
use exo_control::surface::SurfaceGains;

/// Super-twisting drives a perturbed first-order sliding variable ṡ = u_m + w(t), |ẇ| ≤ 1.5,
/// to a neighbourhood of zero set only by the sampling (|s| ~ k2·dt²) in finite time, and holds
/// it there; with gains that satisfy eqs. 24 and 25.
#[test]
fn finite_time_convergence_under_perturbation() {
    let k2 = 6.0;
    let g = SuperTwistingGains { k1: 1.1 * k1_lower_bound(k2), k2, k3: 0.1 };
    let dt = 1e-4;
    let mut st = SuperTwisting::default();
    let mut s = 2.0;
    let mut reached = None;
    let mut worst_after = 0.0f64;
    for k in 0..200_000 {
        let t = k as f64 * dt;
        let w = 0.8 + 0.5 * (3.0 * t).sin();
        let u = st.output(&g, s);
        st.advance(&g, s, dt);
        s += dt * (u + w);
        if reached.is_none() && s.abs() < 1e-3 {
            reached = Some(t);
        }
        if t > 5.0 {
            worst_after = worst_after.max(s.abs());
        }
    }
    let t_reach = reached.expect("s reached the origin");
    assert!(t_reach < 3.0, "reached at {t_reach}");
    assert!(worst_after < 1e-3, "|s| after 5 s: {worst_after}");
}

/// Without the integral term (k2 = 0) a constant perturbation is not rejected: |s| stays
/// away from zero, which is why eq. 10 carries z_m.
#[test]
fn integral_term_is_what_rejects_the_perturbation() {
    let g = SuperTwistingGains { k1: 2.0, k2: 0.0, k3: 0.0 };
    let (dt, mut st, mut s) = (1e-4, SuperTwisting::default(), 1.0);
    for _ in 0..100_000 {
        let u = st.output(&g, s);
        st.advance(&g, s, dt);
        s += dt * (u + 1.0);
    }
    assert!((s - 0.25).abs() < 1e-3, "s settles where k1 √s = 1: {s}");
}

/// On s = 0 the tracking error obeys e1''' + c3 e1'' + c2 e1' + c1 e1 = 0, whose roots are
/// the placed poles −ω_p (double) and −z (eq. 11 with the paper's rule).
#[test]
fn surface_poles_are_where_placed() {
    let c = SurfaceGains::from_poles(2.0, 12.0);
    assert_eq!((c.c1, c.c2, c.c3), (288.0, 192.0, 26.0));
    let p = |x: f64| x * x * x + c.c3 * x * x + c.c2 * x + c.c1;
    for root in [-2.0, -12.0] {
        assert!(p(root).abs() < 1e-9, "p({root}) = {}", p(root));
    }
    // −12 is a double root: p'(−12) = 0.
    let dp = |x: f64| 3.0 * x * x + 2.0 * c.c3 * x + c.c2;
    assert!(dp(-12.0).abs() < 1e-9);
    // Integrating the error dynamics from e1 = 1 decays like e^{−2t}.
    let (mut e, dt) = ([1.0f64, 0.0, 0.0], 1e-4);
    for _ in 0..30_000 {
        let e3 = -(c.c1 * e[0] + c.c2 * e[1] + c.c3 * e[2]);
        e = [e[0] + dt * e[1], e[1] + dt * e[2], e[2] + dt * e3];
    }
    let expect = 1.0f64 * (-2.0f64 * 3.0).exp() * 1.39; // residue of the −2 pole for e1(0)=1
    assert!(e[0] > 0.0 && e[0] < 2.0 * expect, "e1(3 s) = {}", e[0]);
}
