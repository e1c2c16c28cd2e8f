//! A remote host's clock as the bridge importing its deployment measures it
//! (`posebus/remote/<deployment>/clock`): the offset and drift every imported time stamp
//! is translated with.

use bytemuck::{Pod, Zeroable};
use iceoryx2::prelude::*;

use crate::Name;
use crate::validate::{InvalidSample, check_finite, check_name};

/// Bits of [`PeerClock::flags`].
pub mod peer_clock_flags {
    /// Enough exchanges were answered: imported stamps are translated with this estimate
    /// (before, nothing is imported).
    pub const SYNCHRONIZED: u32 = 1 << 0;
    /// The exchanges span long enough for the drift to be estimated (before, it is taken
    /// as 0 and `drift_sigma_ms_per_min` is 0).
    pub const DRIFT_ESTIMATED: u32 = 1 << 1;
    /// No exchange was answered for a second: the peer or the link is lost, and no pose
    /// arrives from it.
    pub const PEER_LOST: u32 = 1 << 2;
    /// Every defined bit.
    pub const ALL: u32 = SYNCHRONIZED | DRIFT_ESTIMATED | PEER_LOST;
}

/// The offset and drift of a remote deployment's clock against this host's, from
/// four-timestamp exchanges (NTP's: the local send and receive times, the remote receive
/// and reply times) filtered over many exchanges.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Pod, Zeroable)]
#[type_name("posebus.PeerClock.v4")]
pub struct PeerClock {
    /// Sequence number of this estimate.
    pub seq: u64,
    /// When it was published (local clock).
    pub t_publish_ns: u64,
    /// The local time at which [`offset_ns`](Self::offset_ns) holds.
    pub t_estimate_ns: u64,
    /// When the newest exchange was answered (local clock; 0 if none yet).
    pub t_last_exchange_ns: u64,
    /// The remote clock minus the local clock at `t_estimate_ns`, ns: a remote stamp `r`
    /// is the local time `r - offset` (corrected for the drift since `t_estimate_ns`).
    pub offset_ns: i64,
    /// A hard bound on the offset's error, ns: each exchange's one-way delays are unknown
    /// but not negative, so its offset is within half its round trip of the truth; the bound
    /// carries those half round trips through the fit.
    pub offset_bound_ns: u64,
    /// The offset's standard deviation from the fit's residuals, ns.
    pub offset_sigma_ns: f64,
    /// How fast the remote clock gains on the local one, ms per minute (the thesis' unit;
    /// 1 ms/min is 16.7 ppm); positive: the remote clock runs fast.
    pub drift_ms_per_min: f64,
    /// The drift's standard deviation from the fit's residuals, ms per minute.
    pub drift_sigma_ms_per_min: f64,
    /// A hard bound on the drift's error, ms per minute (the half round trips carried
    /// through the fit's slope, as for the offset).
    pub drift_bound_ms_per_min: f64,
    /// The smallest round trip of the exchanges in the fit, ns.
    pub min_round_trip_ns: u64,
    /// Exchanges answered since the bridge started.
    pub exchanges: u64,
    /// Exchanges that got no answer in time since the bridge started.
    pub lost_exchanges: u64,
    /// Exchanges in the fit (the faster half of the window's round trips).
    pub exchanges_used: u32,
    /// [`peer_clock_flags`] bits.
    pub flags: u32,
    /// The remote deployment's name.
    pub peer: Name,
}

impl PeerClock {
    /// No estimate yet.
    pub const EMPTY: Self = Self {
        seq: 0,
        t_publish_ns: 0,
        t_estimate_ns: 0,
        t_last_exchange_ns: 0,
        offset_ns: 0,
        offset_bound_ns: 0,
        offset_sigma_ns: 0.0,
        drift_ms_per_min: 0.0,
        drift_sigma_ms_per_min: 0.0,
        drift_bound_ms_per_min: 0.0,
        min_round_trip_ns: 0,
        exchanges: 0,
        lost_exchanges: 0,
        exchanges_used: 0,
        flags: 0,
        peer: Name::EMPTY,
    };

    /// Whether imported stamps are translated with it.
    pub fn is_synchronized(&self) -> bool {
        self.flags & peer_clock_flags::SYNCHRONIZED != 0
    }

    /// Checks the name, the flags and that every number is finite and not negative where
    /// it cannot be.
    ///
    /// # Errors
    /// The first violation found.
    pub fn validate(&self) -> Result<(), InvalidSample> {
        check_name(&self.peer, "peer")?;
        if self.flags & !peer_clock_flags::ALL != 0 {
            return Err(InvalidSample::UnknownValue { field: "flags" });
        }
        check_finite(
            &[
                self.offset_sigma_ns,
                self.drift_ms_per_min,
                self.drift_sigma_ms_per_min,
                self.drift_bound_ms_per_min,
            ],
            "peer_clock",
        )?;
        if self.offset_sigma_ns < 0.0
            || self.drift_sigma_ms_per_min < 0.0
            || self.drift_bound_ms_per_min < 0.0
        {
            return Err(InvalidSample::OutOfRange {
                field: "peer_clock.sigma",
            });
        }
        Ok(())
    }
}
