//! Fault-suite benchmark (prints figures; asserts nothing): every process kind of a
//! deployment under `posebus up` killed (SIGKILL) and stopped (SIGSTOP) `--rounds` times,
//! one at a time, while a consumer judges every fused pose (see `posebus_tests::faults`).
//! Prints, per process kind and fault: how long until the status was honest (the pose
//! invalid, `optical_lost`, `em_lost`) against its bound, the poses with a false status,
//! how long until the pose (or the restarted process) was back, and the shared memory left
//! in `/dev/shm` after the run.
//!
//! ```sh
//! cargo build --release --workspace --bins
//! cargo bench -p posebus-tests --bench faults -- [--rounds N]
//! ```

use std::time::Duration;

use posebus_tests::Namespace;
use posebus_tests::faults::{Fault, Suite, TARGETS, table};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let rounds = posebus_tests::bench_arg(&args, "--rounds", 3);
    println!(
        "fault suite: {rounds} rounds of SIGKILL and SIGSTOP per process, binaries in {}",
        posebus_tests::bin_dir().display()
    );
    let ns = Namespace::new("faultbench");
    let mut suite = Suite::start_steady(&ns);
    let mut outcomes = Vec::new();
    for round in 0..rounds {
        for target in TARGETS {
            for fault in Fault::ALL {
                let outcome = suite.inject(target, fault, Duration::from_secs(25));
                println!(
                    "round {round}: {} {}: honest {:?} ms, false {}, back {:?} ms",
                    fault.name(),
                    target.name,
                    outcome.honest_after_ms.map(|v| v.round()),
                    outcome.false_statuses,
                    outcome.recovered_after_ms.map(|v| v.round())
                );
                outcomes.push(outcome);
                if !suite.wait_steady(Duration::from_secs(30)) {
                    println!("  not steady again within 30 s");
                }
            }
        }
    }
    let (clean, _) = suite.stop();
    let leftovers = posebus_tests::faults::leftovers(&ns);
    println!(
        "\nposebus up exited {}",
        if clean { "0" } else { "with an error" }
    );
    println!("{}", table(&outcomes, leftovers.len()));
}
