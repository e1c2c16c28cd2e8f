//! The posebus scene simulator.
//!
//! Ground-truth motion of the deployment's tools along the thesis' trajectory classes
//! ([`trajectory`]), seen by models of the simulated devices ([`scene`]): an optical
//! tracker (marker geometry, per-axis noise, occlusion schedules hiding 1..all markers) and
//! an EM tracker (the coil on the same tool, noise, an optional static distortion field).
//! The scene is independent of any transport: [`direct`] publishes its measurements
//! straight into the channels; [`ndi`] emulates NDI devices on pseudo-terminals, speaking
//! their wire protocol from the same measurements.
#![deny(missing_docs)]

pub mod direct;
pub mod ndi;
pub mod scene;
pub mod trajectory;
pub mod watertank;
pub mod watertank_files;
