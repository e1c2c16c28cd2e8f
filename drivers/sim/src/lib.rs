//! The posebus simulator process.
//!
//! It plays the deployment's simulated devices from the scene (`posebus_scene`): [`direct`]
//! publishes their measurements straight into the channels; [`ndi`] emulates NDI devices on
//! pseudo-terminals, speaking their wire protocol from the same measurements, and [`mti`]
//! an Xsens MTi inertial unit on a tool, on the Xbus protocol; [`phantom`] writes the
//! simulated phantom's image, landmarks and registration; [`watertank`]
//! simulates the thesis' water-tank ultrasound session and writes its files.
#![deny(missing_docs)]

pub mod direct;
pub mod mti;
pub mod ndi;
pub mod phantom;
pub mod pty;
pub mod watertank;
pub mod watertank_files;
