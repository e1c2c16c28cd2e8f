//! The posebus navigation display: what a surgeon looks at.
//!
//! At the screen's rate (default 60 Hz) it draws, from the newest fused poses, three
//! orthogonal views of the tracker volume (axial, coronal, sagittal) with each tool's tip,
//! axis and recent trail, the configured target point and each tip's distance to it, each
//! tool's status in plain words and colours (tracked, partial, EM-aided, predicted, STALE)
//! with its marker count and pose age, the EM distortion indicator, and the newest
//! ultrasound frame with its age. A pose that is not valid by the display's own clock is
//! never drawn as tracked: the tool turns grey and hollow under a red banner.
//!
//! The pieces are separate so each can be tested alone: [`layout`] (where things go, and
//! the projection of tracker millimetres to pixels), [`status`] (states, words, colours),
//! [`trail`] (the tip's recent path), [`video`] (the ultrasound pane) and [`render`] (the
//! drawing, with OpenCV's imgproc). The binary `posebus-display` reads the channels and
//! shows the canvas in a highgui window, or writes it as PNG snapshots (`--headless`).
#![deny(missing_docs)]

pub mod image;
pub mod layout;
pub mod render;
pub mod status;
pub mod trail;
pub mod video;

pub use layout::{Layout, View};
pub use render::{Model, Renderer, ToolModel};
pub use status::{Banner, Bgr, ToolState};
