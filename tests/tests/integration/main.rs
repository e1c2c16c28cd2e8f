//! posebus's cross-process integration tests, in one test binary: each test starts the
//! real binaries in its own iceoryx2 namespace. Build the binaries first
//! (`cargo build --workspace --all-targets`; `./dev test` does). `layers` checks the
//! workspace's manifests against the crate table.

mod bridge;
mod calibrate;
mod cli;
mod client_c;
mod display;
mod faults;
mod generator;
mod igtl;
mod imu;
mod layers;
mod monitor;
mod ndi;
mod pipeline;
mod record;
mod reference;
mod systemd;
mod us;
