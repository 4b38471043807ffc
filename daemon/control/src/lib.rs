//! The SOSMCC control law of the paper (second-order sliding-mode composite control of a
//! flexible lower-limb exoskeleton), its two baselines, and the gain checker.
//!
//! Pure: no I/O, no threads, no heap allocation, no panics on finite input, `no_std` without the
//! default `std` feature. Every controller step returns a finite torque: a non-finite
//! intermediate is caught at the output, reported in [`Output::non_finite`], and replaced by
//! zero torque, so no NaN can reach the motor.
//!
//! Units are SI throughout (rad, rad/s, N·m); degrees appear only in [`reference`]'s
//! constructors, which take the paper's figures as printed.
//!
//! State (paper eqs. 2, 3): x1 = q, x2 = q̇, x3 = θ − q, x4 = θ̇ − q̇, with
//! ẋ2 = b1·x3 + d1 and ẋ4 = J⁻¹τ − a3·x3 + d2 ([`NominalModel`]).
#![cfg_attr(not(feature = "std"), no_std)]

pub mod controller;
pub mod excitation;
pub mod exercise;
pub mod gains;
pub mod math;
pub mod model;
pub mod observer;
pub mod pd;
pub mod reference;
pub mod smc;
pub mod sosmcc;
pub mod super_twisting;
pub mod surface;

pub use controller::{AnyController, Controller, ControllerKind, Measurement, Output, Terms};
pub use model::NominalModel;
pub use reference::{RefSample, Reference};
