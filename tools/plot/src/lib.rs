//! What every PNG plot of posebus shares (the evaluation's figures, the latency monitor's
//! report, the temporal calibration's plot): the label font, read once from Debian's
//! fonts-dejavu-core and registered with plotters as `"sans-serif"`, and the palette.
//!
//! ```no_run
//! posebus_plot::register_font().expect("fonts-dejavu-core is installed");
//! let first_series = posebus_plot::PALETTE[0];
//! # let _ = first_series;
//! ```
#![deny(missing_docs)]

use plotters::style::{FontStyle, RGBColor};

/// Where the font for plot labels is read from (Debian's fonts-dejavu-core).
pub const FONT_PATH: &str = "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf";

/// Series colours, in the order series take them (the first six of Tableau 10).
pub const PALETTE: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

/// The colour of a reference series (shown for comparison, not the subject of the plot).
pub const REFERENCE_GREY: RGBColor = RGBColor(120, 120, 120);

/// The label font could not be registered.
#[derive(Debug, Clone, thiserror::Error)]
#[error("{0}")]
pub struct FontError(String);

/// Registers the label font as `"sans-serif"` (once per process; later calls return the
/// first call's outcome).
///
/// # Errors
/// [`FontError`] when the font file is missing or is not a usable font.
pub fn register_font() -> Result<(), FontError> {
    static REGISTERED: std::sync::OnceLock<Result<(), FontError>> = std::sync::OnceLock::new();
    REGISTERED
        .get_or_init(|| {
            let bytes = std::fs::read(FONT_PATH).map_err(|e| {
                FontError(format!(
                    "{FONT_PATH}: {e} (install Debian's fonts-dejavu-core)"
                ))
            })?;
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
                .map_err(|_| FontError(format!("{FONT_PATH} is not a usable font")))
        })
        .clone()
}
