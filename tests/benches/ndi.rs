//! NDI driver benchmark (prints figures; asserts nothing): the release `posebus-ndi` against
//! the emulated Polaris at every line rate the host can set, with 1 and 3 tools and marker
//! positions (BX:080B), then against an emulated Vega (60 Hz) and Vega XT (400 Hz) over TCP,
//! polled with BX and BX2 and streamed (STREAM of BX2), with 1 and 4 tools: frames
//! published per second, the share of device frames fetched, the reply size, and the
//! driver's receive-to-publish latency (from the reply's last byte to its frame in shared
//! memory: the time beyond the transfer itself).
//!
//! ```sh
//! cargo build --release --workspace --bins
//! cargo bench -p posebus-tests --bench ndi -- [--seconds S]
//! ```

use std::time::Duration;

use posebus_tests::ndi::{Setup, deployment};
use posebus_tests::{Namespace, free_port};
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
            let setup = Setup {
                optical_baud: baud,
                ..tool_setup(tools)
            };
            let summary = run("polaris", &setup, seconds);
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
    println!(
        "\nRESULT | model (TCP) | Hz | reply | tools | reply bytes | published Hz | fetched % | receive-to-publish p50 us | p99 us |"
    );
    for (model, rate_hz) in [("vega", 60.0), ("vega-xt", 400.0)] {
        for reply in ["bx", "bx2", "stream"] {
            for tools in [1usize, 4] {
                let setup = Setup {
                    optical_tcp_port: Some(free_port()),
                    optical_rate_hz: rate_hz,
                    reply,
                    ..tool_setup(tools)
                };
                let summary = run(model, &setup, seconds);
                let published = summary["frames_published"].as_f64().unwrap_or(0.0);
                let missed = summary["frames_missed"].as_f64().unwrap_or(0.0);
                println!(
                    "RESULT | {model} | {rate_hz} | {reply} | {tools} | {:.0} | {:.1} | {:.1} | {:.1} | {:.1} |",
                    summary["reply_bytes_p50"].as_f64().unwrap_or(0.0),
                    summary["rate_hz"].as_f64().unwrap_or(0.0),
                    100.0 * published / (published + missed).max(1.0),
                    summary["receive_to_publish_us_p50"].as_f64().unwrap_or(0.0),
                    summary["receive_to_publish_us_p99"].as_f64().unwrap_or(0.0),
                );
            }
        }
    }
}

/// `tools` moving wired tools, no occlusion.
fn tool_setup(tools: usize) -> Setup<'static> {
    let names = ["pointer", "reference", "probe", "needle"];
    Setup {
        tools: names[..tools].iter().map(|n| (*n, None, true)).collect(),
        occlusion: false,
        ..Setup::default()
    }
}

fn run(model: &str, setup: &Setup, seconds: u64) -> Value {
    let ns = Namespace::new("bench_ndi");
    let config = ns.file("deployment.toml", &deployment(model, setup));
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
