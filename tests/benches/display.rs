//! Navigation display benchmark (prints figures; asserts nothing): does the display drawing
//! at 60 Hz change the fusion loop's wake-up lateness or the robot loop's receive latency?
//! Alternating rounds in one session: the simulated pipeline (simulator, fusion, robot
//! loop, video driver) alone, then with `posebus-display --headless` drawing every frame
//! (three views, the panel and the 720x576 ultrasound image) at 60 Hz.
//!
//! ```sh
//! cargo build --release --workspace --bins
//! cargo bench -p posebus-tests --bench display -- [--rounds N] [--seconds S]
//! ```

use std::time::Duration;

use posebus_tests::{BaselinePipeline, Namespace};
use serde_json::Value;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let value = |name: &str, default: u64| posebus_tests::bench_arg(&args, name, default);
    let rounds = value("--rounds", 3);
    let seconds = value("--seconds", 20);
    let _ = posebus_tests::bin("posebus-display");
    println!(
        "display benchmark: {rounds} rounds x {seconds} s per side, display at 60 Hz headless, binaries in {}",
        posebus_tests::bin_dir().display()
    );
    println!(
        "RESULT | round | side | fusion lateness p50 us | p99 us | robot loop receive p50 us | p99 us | display frames/s | render p50 ms | p99 ms |"
    );
    for round in 1..=rounds {
        for with_display in [false, true] {
            let r = run(with_display, seconds);
            let display = match &r.display {
                Some(d) => format!(
                    "{:.1} | {:.2} | {:.2}",
                    d.frames_per_s, d.render_p50_ms, d.render_p99_ms
                ),
                None => "- | - | -".to_string(),
            };
            println!(
                "RESULT | {round} | {} | {:.1} | {:.1} | {:.1} | {:.1} | {display} |",
                if with_display {
                    "with display"
                } else {
                    "alone"
                },
                r.fusion_lateness_p50_ns / 1e3,
                r.fusion_lateness_p99_ns / 1e3,
                r.receive_p50_ns / 1e3,
                r.receive_p99_ns / 1e3,
            );
        }
    }
}

struct DisplayFigures {
    frames_per_s: f64,
    render_p50_ms: f64,
    render_p99_ms: f64,
}

struct Round {
    fusion_lateness_p50_ns: f64,
    fusion_lateness_p99_ns: f64,
    receive_p50_ns: f64,
    receive_p99_ns: f64,
    display: Option<DisplayFigures>,
}

fn run(with_display: bool, seconds: u64) -> Round {
    let ns = Namespace::new("bench_display");
    let pipeline = BaselinePipeline::start(&ns);
    let mut display = with_display.then(|| {
        ns.spawn(
            "posebus-display",
            &[
                "--config",
                &pipeline.config,
                "--headless",
                "--rate-hz",
                "60",
                "--summary",
            ],
        )
    });
    std::thread::sleep(Duration::from_secs(seconds + 2));
    let baseline = pipeline.stop();
    let display_summary = display.as_mut().map(posebus_tests::summary_on_stop);
    let number = |v: &Value| v.as_f64().unwrap_or(f64::NAN);
    Round {
        fusion_lateness_p50_ns: baseline.fusion_lateness_p50_ns,
        fusion_lateness_p99_ns: baseline.fusion_lateness_p99_ns,
        receive_p50_ns: baseline.receive_p50_ns,
        receive_p99_ns: baseline.receive_p99_ns,
        display: display_summary.map(|d| DisplayFigures {
            frames_per_s: number(&d["frames"]) / (seconds + 2) as f64,
            render_p50_ms: number(&d["render_ns"]["p50"]) / 1e6,
            render_p99_ms: number(&d["render_ns"]["p99"]) / 1e6,
        }),
    }
}
