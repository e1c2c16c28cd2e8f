//! `posebus-ndi`: the driver for NDI Combined API trackers (Polaris Spectra/Vicra/Vega optical,
//! Aurora electromagnetic) on a serial line or over TCP (Vega, Lyra).
//!
//! [`session`] runs the CAPI session (probe, line rate, tools, tracking) over a [`link`],
//! which frames replies over a [`wire`] (a serial port or a TCP connection); [`driver`] is
//! the acquisition loop that stamps each new device frame by its frame counter (through
//! `posebus_math::frame_clock`), publishes it into shared memory and recovers from every
//! failure by a full re-initialization. The wire format itself is in
//! `posebus-ndi-capi`.
#![deny(missing_docs)]

pub mod driver;
pub mod link;
pub mod pacing;
pub mod session;
pub mod wire;
