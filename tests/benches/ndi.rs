//! NDI driver benchmark (prints figures; asserts nothing): the release `posebus-ndi` against
//! the emulated Polaris at every line rate the host can set, with 1 and 3 tools and marker
//! positions (BX:080B): frames published per second, the share of device frames fetched,
//! the reply size, and the driver's receive-to-publish latency (from the reply's last byte
//! to its frame in shared memory: the time beyond the serial transfer itself).
//!
//! ```sh
//! cargo build --release --workspace --bins
//! cargo bench -p posebus-tests --bench ndi -- [--seconds S]
//! ```

use std::time::Duration;

use posebus_tests::Namespace;
use posebus_tests::ndi::{Setup, deployment};
use serde_json::Value;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let seconds = posebus_tests::bench_arg(&args, "--seconds", 8);
    let _ = posebus_tests::bin("posebus-ndi");
    println!(
        "NDI driver benchmark: emulated Polaris (60 Hz), {seconds} s per case, release binaries in {}",
        posebus_tests::bin_dir().display()
    );
    println!(
        "RESULT | baud | tools | reply bytes | byte budget Hz | published Hz | fetched % | receive-to-publish p50 us | p99 us |"
    );
    for tools in [1usize, 3] {
        for baud in [9600u32, 19_200, 38_400, 57_600, 115_200, 230_400, 921_600] {
            let summary = run(baud, tools, seconds);
            let bytes = summary["reply_bytes_p50"].as_f64().unwrap_or(0.0);
            let published = summary["frames_published"].as_f64().unwrap_or(0.0);
            let missed = summary["frames_missed"].as_f64().unwrap_or(0.0);
            // The most replies per second the line can carry (10 bits per byte, 12-byte
            // command).
            let budget = f64::from(baud) / 10.0 / (bytes + 12.0);
            println!(
                "RESULT | {baud} | {tools} | {bytes:.0} | {budget:.1} | {:.1} | {:.1} | {:.1} | {:.1} |",
                summary["rate_hz"].as_f64().unwrap_or(0.0),
                100.0 * published / (published + missed).max(1.0),
                summary["receive_to_publish_us_p50"].as_f64().unwrap_or(0.0),
                summary["receive_to_publish_us_p99"].as_f64().unwrap_or(0.0),
            );
        }
    }
}

fn run(baud: u32, tools: usize, seconds: u64) -> Value {
    let ns = Namespace::new("bench_ndi");
    let names = ["pointer", "reference", "probe"];
    let setup = Setup {
        optical_baud: baud,
        tools: names[..tools].iter().map(|n| (*n, None, true)).collect(),
        occlusion: false,
        ..Setup::default()
    };
    let config = ns.file("deployment.toml", &deployment("polaris", &setup));
    let config = config.to_str().unwrap();
    let mut sim = ns.spawn("posebus-sim", &["--config", config]);
    // Session setup at 9600 baud takes a while; the summary counts streaming time only.
    let mut driver = ns.spawn(
        "posebus-ndi",
        &[
            "--config",
            config,
            "--device",
            "optical",
            "--summary",
            "--duration",
            &(seconds + 2).to_string(),
        ],
    );
    let status = driver.wait_timeout(Duration::from_secs(seconds + 30));
    sim.terminate();
    assert!(
        status.is_some_and(|s| s.success()),
        "driver: {}",
        driver.stderr()
    );
    serde_json::from_str(driver.stdout().trim()).expect("summary")
}
