//! What the display says about each tool, in words and colours.
//!
//! A tool's state comes from its newest fused pose judged with the display's own clock
//! ([`FusedPose::is_valid_at`]): only a valid pose is drawn in its state's colour; a stale
//! or never-seen tool is drawn grey and hollow, under a red banner. Colours are BGR (as
//! OpenCV orders them); every state has its own, and no valid state's colour is grey or
//! red.

use posebus_shm_schema::{FusedPose, reference_status, status};

/// A colour as OpenCV orders it: blue, green, red.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Bgr(pub u8, pub u8, pub u8);

impl Bgr {
    /// The colour at `percent` % brightness (for trails).
    pub fn dimmed(self, percent: u8) -> Self {
        let f = |c: u8| (u16::from(c) * u16::from(percent.min(100)) / 100) as u8;
        Self(f(self.0), f(self.1), f(self.2))
    }
}

/// The palette.
pub mod colours {
    use super::Bgr;

    /// A tool updated from a full optical frame.
    pub const TRACKED: Bgr = Bgr(40, 210, 40);
    /// A tool updated from an optical frame with some markers hidden.
    pub const PARTIAL: Bgr = Bgr(0, 215, 235);
    /// A tool whose hidden markers the EM coil stood in for.
    pub const EM_AIDED: Bgr = Bgr(255, 170, 40);
    /// An EM-only tool (no markers) updated from its EM sensor.
    pub const EM_ONLY: Bgr = Bgr(200, 200, 60);
    /// A tool predicted from earlier measurements (still within the validity bound).
    pub const PREDICTED: Bgr = Bgr(230, 80, 230);
    /// A tool that is not valid, drawn at its last valid pose.
    pub const NOT_TRACKED_TOOL: Bgr = Bgr(150, 150, 150);
    /// Warnings: the STALE words and the banner's background.
    pub const ALERT: Bgr = Bgr(20, 20, 220);
    /// The banner's background while the display waits for the pipeline.
    pub const WAITING: Bgr = Bgr(140, 70, 0);
    /// The target point.
    pub const TARGET: Bgr = Bgr(245, 245, 245);
    /// The outline of a tracked probe's ultrasound image in the patient's image.
    pub const ULTRASOUND: Bgr = Bgr(0, 140, 255);
    /// Text.
    pub const TEXT: Bgr = Bgr(235, 235, 235);
    /// Secondary text.
    pub const DIM_TEXT: Bgr = Bgr(160, 160, 160);
    /// The canvas.
    pub const BACKGROUND: Bgr = Bgr(22, 22, 22);
    /// The volume's outline.
    pub const OUTLINE: Bgr = Bgr(90, 90, 90);
    /// The grid.
    pub const GRID: Bgr = Bgr(45, 45, 45);
}

/// How usable a tool's pose is now, as the display shows it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ToolState {
    /// No pose has arrived yet (the pipeline is not running, or not yet).
    Waiting,
    /// Valid, from a full optical frame.
    Tracked,
    /// Valid, from an optical frame with some markers hidden.
    Partial,
    /// Valid, EM data standing in for hidden markers.
    EmAided,
    /// Valid, an EM-only tool updated from its EM sensor.
    EmOnly,
    /// Valid, predicted from earlier measurements.
    Predicted,
    /// Not valid: the newest measurement is older than the validity bound.
    Stale,
    /// Not valid: the engine has never seen the tool.
    NotSeen,
}

impl ToolState {
    /// The state of a tool whose newest pose is `pose` (`None`: none arrived), at `now_ns`.
    ///
    /// ```
    /// use posebus_display::status::ToolState;
    /// use posebus_shm_schema::{FusedPose, status};
    /// let mut pose = FusedPose::EMPTY;
    /// pose.status = status::FULL_OPTICAL;
    /// pose.valid = 1;
    /// pose.t_meas_ns = 1_000_000_000;
    /// pose.valid_for_ns = 50_000_000;
    /// assert_eq!(ToolState::classify(Some(&pose), 1_010_000_000), ToolState::Tracked);
    /// // Published as valid, but older than K by now: stale.
    /// assert_eq!(ToolState::classify(Some(&pose), 1_100_000_000), ToolState::Stale);
    /// assert_eq!(ToolState::classify(None, 0), ToolState::Waiting);
    /// ```
    pub fn classify(pose: Option<&FusedPose>, now_ns: u64) -> Self {
        let Some(p) = pose else {
            return Self::Waiting;
        };
        let never_measured = p.status & status::NOT_INITIALIZED != 0 || p.t_meas_ns == 0;
        if never_measured {
            return Self::NotSeen;
        }
        if !p.is_valid_at(now_ns) {
            return Self::Stale;
        }
        if p.status & status::FULL_OPTICAL != 0 {
            Self::Tracked
        } else if p.status & status::PARTIAL_OPTICAL != 0 {
            Self::Partial
        } else if p.status & status::EM_AIDED != 0 {
            Self::EmAided
        } else if p.status & status::EM_ONLY != 0 {
            Self::EmOnly
        } else if p.status & status::PREDICTED_ONLY != 0 {
            Self::Predicted
        } else {
            // No source bit: the transport rejects such a pose; never call it tracked.
            Self::Stale
        }
    }

    /// Whether the pose may be acted on (drawn as tracked).
    pub fn is_valid(self) -> bool {
        matches!(
            self,
            Self::Tracked | Self::Partial | Self::EmAided | Self::EmOnly | Self::Predicted
        )
    }

    /// The state in plain words.
    pub fn words(self) -> &'static str {
        match self {
            Self::Waiting => "waiting",
            Self::Tracked => "tracked",
            Self::Partial => "partial",
            Self::EmAided => "EM-aided",
            Self::EmOnly => "EM-only",
            Self::Predicted => "predicted",
            Self::Stale => "STALE",
            Self::NotSeen => "NOT SEEN",
        }
    }

    /// The colour of the state's words.
    pub fn colour(self) -> Bgr {
        match self {
            Self::Waiting => colours::DIM_TEXT,
            Self::Tracked => colours::TRACKED,
            Self::Partial => colours::PARTIAL,
            Self::EmAided => colours::EM_AIDED,
            Self::EmOnly => colours::EM_ONLY,
            Self::Predicted => colours::PREDICTED,
            Self::Stale | Self::NotSeen => colours::ALERT,
        }
    }

    /// The colour the tool is drawn in: its state's colour while valid, grey otherwise.
    pub fn tool_colour(self) -> Bgr {
        if self.is_valid() {
            self.colour()
        } else {
            colours::NOT_TRACKED_TOOL
        }
    }
}

/// The markers and age of a pose in words, e.g. `"4/4 markers, age 12 ms"` (with `+IMU`
/// when inertial data contributed, and for a tool with a reference whether its pose
/// relative to it is valid now, and if not which pose limits it).
pub fn detail(pose: &FusedPose, now_ns: u64) -> String {
    let age = match pose.age_at(now_ns) {
        u64::MAX => "never measured".to_string(),
        ns => format!("age {}", duration_words(ns)),
    };
    let imu = if pose.status & status::IMU_AIDED != 0 {
        " +IMU"
    } else {
        ""
    };
    let reference = match reference_words(pose, now_ns) {
        None => String::new(),
        Some(why) => format!(
            ", to {}: {why}",
            pose.reference.reference.as_str().unwrap_or("?")
        ),
    };
    format!(
        "{}/{} markers{imu}, {age}{reference}",
        pose.markers_used, pose.markers_total
    )
}

/// Whether the pose relative to the tool's reference is valid now, in words (`ok`,
/// `reference lost`, `tool lost`, `stale`); `None` for a tool without a reference.
pub fn reference_words(pose: &FusedPose, now_ns: u64) -> Option<&'static str> {
    let r = &pose.reference;
    if r.status & reference_status::NO_REFERENCE != 0 {
        None
    } else if pose.reference_valid_at(now_ns) {
        Some("ok")
    } else if r.status & reference_status::REFERENCE_INVALID != 0 {
        Some("reference lost")
    } else if r.status & reference_status::TOOL_INVALID != 0 {
        Some("tool lost")
    } else {
        Some("stale")
    }
}

/// A duration for a reader: milliseconds below 10 s, else seconds.
pub fn duration_words(ns: u64) -> String {
    if ns < 10_000_000_000 {
        format!("{} ms", ns / 1_000_000)
    } else {
        format!("{:.0} s", ns as f64 * 1e-9)
    }
}

/// The EM distortion indicator: how far the EM and optical poses of a tool disagree.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EmLevel {
    /// The tool has no EM coil in the deployment.
    NoCoil,
    /// No EM data is fused (discrepancy 0).
    NoData,
    /// Below 1 mm and 1 degree.
    Low,
    /// Below 3 mm and 3 degrees.
    Elevated,
    /// 3 mm or 3 degrees and more: EM aiding is unreliable here.
    High,
}

/// Discrepancy below which EM distortion counts as low, mm (and degrees).
pub const EM_LOW_BELOW: f64 = 1.0;
/// Discrepancy from which EM distortion counts as high, mm (and degrees).
pub const EM_HIGH_FROM: f64 = 3.0;

impl EmLevel {
    /// The level of a pose's online optical-EM discrepancy.
    pub fn of(pose: &FusedPose, has_coil: bool) -> Self {
        if !has_coil {
            return Self::NoCoil;
        }
        let mm = pose.em_discrepancy_mm;
        let deg = pose.em_discrepancy_rad.to_degrees();
        if mm == 0.0 && deg == 0.0 {
            Self::NoData
        } else if mm >= EM_HIGH_FROM || deg >= EM_HIGH_FROM {
            Self::High
        } else if mm >= EM_LOW_BELOW || deg >= EM_LOW_BELOW {
            Self::Elevated
        } else {
            Self::Low
        }
    }

    /// The level in words.
    pub fn words(self) -> &'static str {
        match self {
            Self::NoCoil => "no EM coil",
            Self::NoData => "no EM data",
            Self::Low => "low",
            Self::Elevated => "elevated",
            Self::High => "HIGH",
        }
    }

    /// The level's colour.
    pub fn colour(self) -> Bgr {
        match self {
            Self::NoCoil | Self::NoData => colours::DIM_TEXT,
            Self::Low => colours::TRACKED,
            Self::Elevated => colours::PARTIAL,
            Self::High => colours::ALERT,
        }
    }
}

/// What the banner across the top says.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Banner {
    /// Every tool is valid: no warning.
    Clear,
    /// Something has not arrived yet: what the display waits for.
    Waiting(String),
    /// A tool is not valid: do not navigate with it.
    Alert(String),
}

impl Banner {
    /// The banner for tools `(name, state, fused-pose service)`; a tool that is not valid
    /// outweighs one that has not arrived.
    ///
    /// ```
    /// use posebus_display::status::{Banner, ToolState};
    /// let tools = [("pointer", ToolState::Stale, "posebus/fused/pointer")];
    /// assert_eq!(Banner::of(&tools), Banner::Alert("pointer STALE - do not navigate".into()));
    /// ```
    pub fn of(tools: &[(&str, ToolState, &str)]) -> Self {
        let alerts: Vec<String> = tools
            .iter()
            .filter(|(_, state, _)| matches!(state, ToolState::Stale | ToolState::NotSeen))
            .map(|(name, state, _)| format!("{name} {}", state.words()))
            .collect();
        if !alerts.is_empty() {
            return Self::Alert(format!("{} - do not navigate", alerts.join(", ")));
        }
        let waiting: Vec<&str> = tools
            .iter()
            .filter(|(_, state, _)| *state == ToolState::Waiting)
            .map(|(_, _, service)| *service)
            .collect();
        if waiting.is_empty() {
            Self::Clear
        } else {
            Self::Waiting(format!("waiting for {}", waiting.join(", ")))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const NOW: u64 = 10_000_000_000;

    fn pose(source: u32, age_ms: u64) -> FusedPose {
        let mut p = FusedPose::EMPTY;
        p.status = source;
        p.valid = 1;
        p.t_meas_ns = NOW - age_ms * 1_000_000;
        p.valid_for_ns = 50_000_000;
        p.markers_used = 3;
        p.markers_total = 4;
        p
    }

    #[test]
    fn each_source_has_its_words_and_colour_while_valid() {
        let cases = [
            (status::FULL_OPTICAL, ToolState::Tracked, "tracked"),
            (status::PARTIAL_OPTICAL, ToolState::Partial, "partial"),
            (status::EM_AIDED, ToolState::EmAided, "EM-aided"),
            (status::EM_ONLY, ToolState::EmOnly, "EM-only"),
            (status::PREDICTED_ONLY, ToolState::Predicted, "predicted"),
        ];
        let mut seen = Vec::new();
        for (bits, state, words) in cases {
            let s = ToolState::classify(Some(&pose(bits | status::IMU_AIDED, 10)), NOW);
            assert_eq!(s, state);
            assert!(s.is_valid());
            assert_eq!(s.words(), words);
            assert_eq!(s.tool_colour(), s.colour());
            assert_ne!(s.colour(), colours::NOT_TRACKED_TOOL);
            assert_ne!(s.colour(), colours::ALERT);
            assert!(!seen.contains(&s.colour()), "{words} shares a colour");
            seen.push(s.colour());
        }
    }

    #[test]
    fn an_old_or_invalid_pose_is_never_shown_as_tracked() {
        // Valid when published, 60 ms old now (K = 50 ms).
        let old = pose(status::FULL_OPTICAL, 60);
        assert_eq!(ToolState::classify(Some(&old), NOW), ToolState::Stale);
        // The engine marked it invalid (predicted too long).
        let mut invalid = pose(status::PREDICTED_ONLY | status::STALE, 10);
        invalid.valid = 0;
        assert_eq!(ToolState::classify(Some(&invalid), NOW), ToolState::Stale);
        // Never seen.
        let mut never = FusedPose::EMPTY;
        never.t_publish_ns = NOW;
        assert_eq!(ToolState::classify(Some(&never), NOW), ToolState::NotSeen);
        for s in [ToolState::Stale, ToolState::NotSeen, ToolState::Waiting] {
            assert!(!s.is_valid());
            assert_eq!(s.tool_colour(), colours::NOT_TRACKED_TOOL);
        }
        assert_eq!(ToolState::Stale.colour(), colours::ALERT);
    }

    #[test]
    fn the_detail_names_markers_age_and_imu() {
        let p = pose(status::PARTIAL_OPTICAL | status::IMU_AIDED, 12);
        assert_eq!(detail(&p, NOW), "3/4 markers +IMU, age 12 ms");
        assert_eq!(
            detail(&FusedPose::EMPTY, NOW),
            "0/0 markers, never measured"
        );
        assert_eq!(duration_words(42_000_000_000), "42 s");
        let mut relative = p;
        relative.reference.reference = posebus_shm_schema::Name::new("patient").unwrap();
        relative.reference.status = reference_status::REFERENCE_INVALID;
        assert_eq!(
            detail(&relative, NOW),
            "3/4 markers +IMU, age 12 ms, to patient: reference lost"
        );
        relative.reference.status = 0;
        relative.reference.valid = 1;
        relative.reference.t_meas_ns = p.t_meas_ns;
        assert_eq!(
            detail(&relative, NOW),
            "3/4 markers +IMU, age 12 ms, to patient: ok"
        );
    }

    #[test]
    fn em_distortion_levels() {
        let mut p = pose(status::FULL_OPTICAL, 1);
        assert_eq!(EmLevel::of(&p, false), EmLevel::NoCoil);
        assert_eq!(EmLevel::of(&p, true), EmLevel::NoData);
        p.em_discrepancy_mm = 0.4;
        assert_eq!(EmLevel::of(&p, true), EmLevel::Low);
        p.em_discrepancy_rad = 2f64.to_radians();
        assert_eq!(EmLevel::of(&p, true), EmLevel::Elevated);
        p.em_discrepancy_mm = 5.0;
        assert_eq!(EmLevel::of(&p, true), EmLevel::High);
        assert_eq!(EmLevel::High.colour(), colours::ALERT);
    }

    #[test]
    fn the_banner_warns_first_then_says_what_it_waits_for() {
        let fine = [("a", ToolState::Tracked, "posebus/fused/a")];
        assert_eq!(Banner::of(&fine), Banner::Clear);
        let waiting = [
            ("a", ToolState::Tracked, "posebus/fused/a"),
            ("b", ToolState::Waiting, "posebus/fused/b"),
        ];
        assert_eq!(
            Banner::of(&waiting),
            Banner::Waiting("waiting for posebus/fused/b".into())
        );
        let both = [
            ("a", ToolState::NotSeen, "posebus/fused/a"),
            ("b", ToolState::Waiting, "posebus/fused/b"),
        ];
        assert_eq!(
            Banner::of(&both),
            Banner::Alert("a NOT SEEN - do not navigate".into())
        );
    }

    #[test]
    fn dimming_scales_each_channel() {
        assert_eq!(Bgr(200, 100, 50).dimmed(50), Bgr(100, 50, 25));
        assert_eq!(Bgr(200, 100, 50).dimmed(250), Bgr(200, 100, 50));
    }
}
