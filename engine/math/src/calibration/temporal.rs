//! Temporal calibration: how much later one stream stamps the same motion than another,
//! e.g. the ultrasound video against the tracker (the thesis' and PLUS' water-tank use case).
//!
//! A probe moves up and down over a water tank. The tracker sees the motion as the probe's
//! position on its principal motion axis ([`principal_axis_positions`]); the ultrasound
//! video sees it as the depth of the tank bottom, a bright line in each image
//! ([`detect_line`]). Both become a [`Signal`] (time in seconds, value in the stream's own
//! unit), and [`estimate_lag`] finds the time shift that best aligns them by normalized
//! cross-correlation (or SSD) on a 1 ms grid, with sub-millisecond parabolic refinement.
//!
//! Pure math: no I/O, no clock, no image library. Calibration runs at setup, never in a
//! tick, so these functions allocate. Bad input is refused with a [`TemporalError`] that
//! says what to record instead: never a silently wrong lag.

pub mod lag;
pub mod line;
pub mod signal;

#[cfg(test)]
mod plus_data;

pub use lag::{LagEstimate, LagMetric, LagOptions, LagScore, Polarity, estimate_lag};
pub use line::{GrayImage, LineFit, LineParams, Roi, detect_line};
pub use signal::{Signal, principal_axis_positions};

/// Which of the two signals given to [`estimate_lag`] an error is about.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stream {
    /// The first signal (the reference, usually the tracker).
    First,
    /// The second signal (the one whose lag is measured, usually the video).
    Second,
}

impl std::fmt::Display for Stream {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Stream::First => "first",
            Stream::Second => "second",
        })
    }
}

/// Why a signal, an image or a lag estimate was refused. `Copy` and string-free.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum TemporalError {
    /// Timestamps and values (or positions) of different lengths.
    #[error("{times} timestamps but {values} values")]
    LengthMismatch {
        /// Number of timestamps.
        times: usize,
        /// Number of values.
        values: usize,
    },
    /// A timestamp or a value is NaN or infinite.
    #[error("sample {index}: its {what} is NaN or infinite")]
    NonFinite {
        /// Index of the sample.
        index: usize,
        /// `"time"`, `"value"` or `"position"`.
        what: &'static str,
    },
    /// Timestamps that do not strictly increase.
    #[error(
        "timestamp {index} is not later than the one before: sort the samples and drop duplicates"
    )]
    TimeNotIncreasing {
        /// Index of the first sample not later than its predecessor.
        index: usize,
    },
    /// An image buffer too small for its width, height and stride.
    #[error(
        "a {width} x {height} image with stride {stride} needs more than the {len} bytes given"
    )]
    ImageLayout {
        /// Width, px.
        width: usize,
        /// Height, px.
        height: usize,
        /// Bytes from one row to the next.
        stride: usize,
        /// Bytes given.
        len: usize,
    },
    /// An option out of its range (rejected, never clamped).
    #[error("invalid option {option}: {why}")]
    InvalidOption {
        /// The option's field name.
        option: &'static str,
        /// Its valid range.
        why: &'static str,
    },
    /// A signal moves less than its swing threshold over the usable time.
    #[error(
        "{stream} signal: it swings {swing:.3} (2nd to 98th percentile), less than the {needed} needed: move the probe further"
    )]
    TooLittleMotion {
        /// Which signal.
        stream: Stream,
        /// Its swing, in the signal's own unit.
        swing: f64,
        /// The threshold of the options.
        needed: f64,
    },
    /// Too few samples of a signal (in total or in the overlap).
    #[error(
        "{stream} signal: {found} samples where they overlap, at least {needed} are needed: record longer"
    )]
    TooFewSamples {
        /// Which signal.
        stream: Stream,
        /// Samples found.
        found: usize,
        /// Samples needed.
        needed: usize,
    },
    /// The signals overlap too briefly once every candidate lag must fit.
    #[error(
        "the signals overlap for {overlap_s:.3} s over the whole lag search, at least {needed_s} s are needed: record both streams together for longer"
    )]
    OverlapTooShort {
        /// Usable overlap, s.
        overlap_s: f64,
        /// The options' minimum, s.
        needed_s: f64,
    },
    /// The signals span more time than the 1 ms grid may hold.
    #[error(
        "the signals span {span_s:.0} s, more than the {max_s:.0} s the grid may hold: cut the recording"
    )]
    SpanTooLong {
        /// Span to resample, s.
        span_s: f64,
        /// The most the grid holds, s.
        max_s: f64,
    },
    /// The best match is at the border of the search range: the true lag may be outside it.
    #[error(
        "the best lag {lag_s:.3} s is at the edge of the +-{max_lag_s} s search range: widen it or check the streams belong together"
    )]
    PeakAtSearchEdge {
        /// The best candidate lag, s.
        lag_s: f64,
        /// The search range of the options, s.
        max_lag_s: f64,
    },
    /// No candidate lag gave a finite score (the signals are flat where they overlap).
    #[error("no candidate lag gives a finite score: the signals are flat where they overlap")]
    NoPeak,
}
