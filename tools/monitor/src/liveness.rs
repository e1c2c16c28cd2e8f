//! Whether a channel's publisher is alive: waiting (nothing yet), live, silent (no sample
//! for many periods while its publisher is still attached) or dead (no sample and the
//! publisher is gone, or iceoryx2 reports a node attached to the channel dead).

use serde::Serialize;

/// A channel is silent after this many expected periods without a sample...
pub const SILENT_PERIODS: f64 = 10.0;
/// ...but never sooner than this (the hypervisor stalls vCPUs for up to 230 ms), ns.
pub const MIN_SILENCE_NS: u64 = 1_000_000_000;

/// The liveness of a channel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ChannelState {
    /// The channel does not exist yet, or has had no sample yet.
    Waiting,
    /// Samples arrive.
    Live,
    /// No sample for longer than the silence bound, its publisher still attached.
    Silent,
    /// No sample for longer than the silence bound and its publisher is gone or dead.
    Dead,
}

impl ChannelState {
    /// Lower-case name, as in the report.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Waiting => "waiting",
            Self::Live => "live",
            Self::Silent => "silent",
            Self::Dead => "dead",
        }
    }
}

/// What the monitor knows about a channel at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observed {
    /// Receive time of the newest sample, ns (`None`: none yet).
    pub last_sample_ns: Option<u64>,
    /// The expected interval between samples, ns (`None`: unknown).
    pub expected_period_ns: Option<f64>,
    /// Publishers attached now.
    pub publishers: usize,
    /// Whether iceoryx2 reports a dead node attached to the channel.
    pub dead_node: bool,
}

/// How long a channel with this expected period may go without a sample, ns.
pub fn silence_bound_ns(expected_period_ns: Option<f64>) -> u64 {
    let periods = expected_period_ns.map_or(0.0, |p| p * SILENT_PERIODS);
    (periods as u64).max(MIN_SILENCE_NS)
}

/// The state of a channel at `now_ns`.
pub fn classify(now_ns: u64, o: &Observed) -> ChannelState {
    let Some(last) = o.last_sample_ns else {
        return ChannelState::Waiting;
    };
    if now_ns.saturating_sub(last) <= silence_bound_ns(o.expected_period_ns) {
        ChannelState::Live
    } else if o.publishers == 0 || o.dead_node {
        ChannelState::Dead
    } else {
        ChannelState::Silent
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn observed(last: Option<u64>, publishers: usize, dead_node: bool) -> Observed {
        Observed {
            last_sample_ns: last,
            expected_period_ns: Some(1e9 / 60.0),
            publishers,
            dead_node,
        }
    }

    #[test]
    fn states_follow_samples_and_publishers() {
        let now = 100_000 * MS;
        assert_eq!(
            classify(now, &observed(None, 1, false)),
            ChannelState::Waiting
        );
        assert_eq!(
            classify(now, &observed(Some(now - 200 * MS), 1, false)),
            ChannelState::Live
        );
        // A stall of the VM shorter than the bound keeps it live.
        assert_eq!(
            classify(now, &observed(Some(now - 900 * MS), 1, false)),
            ChannelState::Live
        );
        assert_eq!(
            classify(now, &observed(Some(now - 1500 * MS), 1, false)),
            ChannelState::Silent
        );
        assert_eq!(
            classify(now, &observed(Some(now - 1500 * MS), 0, false)),
            ChannelState::Dead
        );
        assert_eq!(
            classify(now, &observed(Some(now - 1500 * MS), 1, true)),
            ChannelState::Dead
        );
        // A dead subscriber's node does not make a flowing channel dead.
        assert_eq!(
            classify(now, &observed(Some(now - 10 * MS), 1, true)),
            ChannelState::Live
        );
    }

    #[test]
    fn slow_channels_get_ten_periods() {
        assert_eq!(silence_bound_ns(Some(1e9)), 10_000 * MS);
        assert_eq!(silence_bound_ns(Some(1e6)), MIN_SILENCE_NS);
        assert_eq!(silence_bound_ns(None), MIN_SILENCE_NS);
    }
}
