//! `posebus-imu`: the driver for Xsens MTi inertial measurement units on a serial line.
//!
//! [`session`] brings the device from whatever it was doing to measuring what posebus
//! asks for (configuration state, identity, line rate, output configuration, measurement)
//! over a [`line`]; [`clock`] unwraps the device's packet counter and 10 kHz sample time;
//! [`driver`] is the acquisition loop that stamps every `MTData2` sample by the device's
//! clock (through `posebus_math::frame_clock`), publishes it into shared memory and
//! recovers from every failure by a full re-initialization. The wire format itself is in
//! `posebus-xbus`.
#![deny(missing_docs)]

pub mod clock;
pub mod driver;
pub mod line;
pub mod session;
