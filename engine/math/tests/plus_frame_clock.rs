//! The frame-counter filter on timestamps recorded from a real tracker by PLUS
//! (`TimestampFilteringTest.igs.mha`: frame numbers and raw arrival times, plus the times
//! PLUS's own filter gave them).

// The test prints the jitter figures it compares (the math crate's lint forbids printing
// in the library).
#![allow(clippy::disallowed_macros)]

use std::path::PathBuf;

use posebus_math::frame_clock::{FrameClock, WINDOW};
use posebus_seqfile::Sequence;

struct Frame {
    number: u32,
    unfiltered_s: f64,
    plus_filtered_s: f64,
}

/// The frame numbers and both timestamps of every frame of the recording.
fn read_frames() -> Vec<Frame> {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data/plus/TimestampFilteringTest.igs.mha");
    let sequence = Sequence::read(&path).unwrap_or_else(|e| panic!("{e}"));
    sequence
        .frames()
        .iter()
        .enumerate()
        .map(|(i, frame)| {
            let number = frame
                .frame_number()
                .unwrap_or_else(|| panic!("frame {i} number"));
            Frame {
                number: u32::try_from(number).expect("a 32-bit frame number"),
                unfiltered_s: frame
                    .unfiltered_timestamp_s()
                    .unwrap_or_else(|| panic!("frame {i} arrival time")),
                plus_filtered_s: frame
                    .timestamp_s()
                    .unwrap_or_else(|| panic!("frame {i} filtered time")),
            }
        })
        .collect()
}

/// Timing jitter of a series: the RMS deviation of each step from the series' mean period
/// times the frames it spans, seconds.
fn jitter_s(frames: &[u32], times_s: &[f64]) -> f64 {
    let n = frames.len() - 1;
    let period = (times_s[n] - times_s[0]) / f64::from(frames[n] - frames[0]);
    let sum: f64 = (0..n)
        .map(|k| {
            let expected = period * f64::from(frames[k + 1] - frames[k]);
            let step = times_s[k + 1] - times_s[k];
            (step - expected).powi(2)
        })
        .sum();
    (sum / n as f64).sqrt()
}

#[test]
fn recorded_timestamps_come_out_smoother_than_plus_filtered_them_with_no_frame_dropped() {
    let frames = read_frames();
    assert_eq!(frames.len(), 500, "the recording has 500 frames");
    // The device's nominal rate is 60 Hz; the filter learns the real period from the data.
    let mut clock: FrameClock = FrameClock::new(1e9 / 60.0);
    let t0 = frames[0].unfiltered_s;
    let filtered: Vec<f64> = frames
        .iter()
        .map(|f| {
            let arrival_ns = ((f.unfiltered_s - t0) * 1e9).round() as u64 + 1_000_000_000;
            let out = clock.filter(f.number, arrival_ns);
            assert!(out.t_ns <= arrival_ns, "never later than the arrival");
            (out.t_ns - 1_000_000_000) as f64 * 1e-9 + t0
        })
        .collect();
    assert_eq!(filtered.len(), frames.len(), "every frame gets a time");
    assert!(
        filtered.windows(2).all(|w| w[1] > w[0]),
        "times strictly increase"
    );
    assert_eq!(clock.restarts(), 0);
    let numbers: Vec<u32> = frames.iter().map(|f| f.number).collect();
    let raw: Vec<f64> = frames.iter().map(|f| f.unfiltered_s).collect();
    let plus: Vec<f64> = frames.iter().map(|f| f.plus_filtered_s).collect();
    let (ours, theirs, unfiltered) = (
        jitter_s(&numbers, &filtered),
        jitter_s(&numbers, &plus),
        jitter_s(&numbers, &raw),
    );
    let settled = |t: &[f64]| jitter_s(&numbers[WINDOW..], &t[WINDOW..]) * 1e3;
    println!(
        "after the first {WINDOW} frames: unfiltered {:.3} ms, PLUS {:.3} ms, posebus {:.3} ms",
        settled(&raw),
        settled(&plus),
        settled(&filtered)
    );
    println!(
        "jitter: unfiltered {:.3} ms, PLUS filtered {:.3} ms, posebus {:.3} ms; fitted period {:.3} ms",
        unfiltered * 1e3,
        theirs * 1e3,
        ours * 1e3,
        clock.period_ns() * 1e-6
    );
    assert!(ours <= theirs, "ours {ours} s, PLUS {theirs} s");
    assert!(
        ours < unfiltered / 5.0,
        "ours {ours} s vs unfiltered {unfiltered} s"
    );
    // The filtered times stay on the arrival times' lower envelope: within the spread of
    // the arrivals, never far off (PLUS's filtered times wander by up to a second).
    let worst = filtered
        .iter()
        .zip(&raw)
        .skip(20)
        .map(|(f, r)| r - f)
        .fold(0.0f64, f64::max);
    assert!(
        worst < 0.1,
        "arrivals at most {worst} s after the filtered times"
    );
}
