//! What the display shows ([`Model`]) and how it is drawn onto the canvas ([`Renderer`]).
//!
//! A valid tool is drawn in its state's colour: a filled disc at the tip, a short line for
//! its axis, its recent trail, a dashed line to the target. A tool that is not valid is
//! drawn grey and hollow at its last valid pose, with "STALE" beside it and a red banner
//! across the top; its trail is dropped. Tool drawings use plain 8-connected lines (no
//! anti-aliasing), so their pixels carry exactly the palette's colours.

use opencv::core::{Mat, Point, Rect, Scalar, Vector};
use opencv::imgproc;
use opencv::prelude::*;
use posebus_shm_schema::FusedPose;

use crate::image::{self, PatientImage};
use crate::layout::{self, CANVAS_HEIGHT, CANVAS_WIDTH, Layout, PixelRect, View};
use crate::status::{
    Banner, Bgr, EmLevel, ToolState, colours, detail, duration_words, reference_words,
};
use crate::trail::Trail;
use crate::video::VideoPane;

/// Length of the axis line drawn from the tip, mm.
pub const AXIS_LENGTH_MM: f64 = 60.0;
/// Radius of the tip's disc (valid) or ring (not valid), pixels.
pub const TIP_RADIUS_PX: i32 = 6;

/// `EMULATED`, `SIMULATED`, `REPLAY` (comma-separated) when the pose is fused from
/// anything but live devices; `None` for live data (or none yet).
pub fn non_live_source(pose: &FusedPose) -> Option<String> {
    (pose.provenance != 0 && !pose.is_live()).then(|| {
        posebus_shm_schema::provenance::names(
            pose.provenance & !posebus_shm_schema::provenance::LIVE,
        )
        .map(str::to_uppercase)
        .collect::<Vec<_>>()
        .join(", ")
    })
}

/// One tool as the display knows it.
#[derive(Debug, Clone)]
pub struct ToolModel {
    /// The tool's name.
    pub name: String,
    /// Its fused-pose channel.
    pub service: String,
    /// Its tip in the tool frame (pivot calibration), if calibrated.
    pub tip_tool_mm: Option<[f64; 3]>,
    /// Whether it carries an EM coil.
    pub has_coil: bool,
    /// The newest pose received.
    pub newest: Option<FusedPose>,
    /// The newest pose that was valid when the display read it.
    pub last_valid: Option<FusedPose>,
    /// Its state at the last update.
    pub state: ToolState,
    /// Fusion processes publishing its poses at the last update.
    pub publishers: usize,
    /// The recent path of its tip.
    pub trail: Trail,
    /// The tool it is tracked relative to (`reference` in the deployment), if any.
    pub reference: Option<String>,
    /// Whether its pose relative to the reference was valid at the last update.
    pub relative_valid: bool,
    /// The newest pose whose reference-relative part was valid when the display read it.
    pub last_valid_relative: Option<FusedPose>,
    /// The recent path of its tip relative to the reference (reference frame).
    pub relative_trail: Trail,
    /// The ultrasound image it carries, if it is a calibrated probe.
    pub ultrasound: Option<posebus_config::ProbeImage>,
}

impl ToolModel {
    /// A tool of the deployment, nothing received yet.
    pub fn new(tool: &posebus_config::Tool, trail: Trail) -> Self {
        Self {
            name: tool.name.clone(),
            service: tool.service(),
            tip_tool_mm: tool.tip_mm,
            has_coil: tool.em.is_some(),
            newest: None,
            last_valid: None,
            state: ToolState::Waiting,
            publishers: 0,
            relative_trail: trail.clone(),
            trail,
            reference: tool.reference.clone(),
            ultrasound: tool.ultrasound.clone(),
            relative_valid: false,
            last_valid_relative: None,
        }
    }

    /// Takes the newest pose (`None`: none ever arrived) judged at `now_ns`: keeps the
    /// last valid pose and extends the trail while valid, drops the trail otherwise.
    pub fn update(&mut self, newest: Option<FusedPose>, publishers: usize, now_ns: u64) {
        self.newest = newest;
        self.publishers = publishers;
        self.state = ToolState::classify(newest.as_ref(), now_ns);
        match newest {
            Some(pose) if self.state.is_valid() => {
                self.last_valid = Some(pose);
                let tip = layout::tip_mm(&pose.tracker_from_tool, self.tip_tool_mm);
                self.trail.push(pose.t_pose_ns, tip);
            }
            _ => self.trail.clear(),
        }
        self.relative_valid = newest.is_some_and(|p| p.reference_valid_at(now_ns));
        match newest {
            Some(pose) if self.relative_valid => {
                self.last_valid_relative = Some(pose);
                let tip = layout::tip_mm(&pose.reference.reference_from_tool, self.tip_tool_mm);
                self.relative_trail.push(pose.t_pose_ns, tip);
            }
            _ => self.relative_trail.clear(),
        }
    }

    /// The reference-relative pose drawn in the image: the newest while valid, else the
    /// last valid one (grey).
    pub fn drawn_relative_pose(&self) -> Option<&FusedPose> {
        if self.relative_valid {
            self.newest.as_ref()
        } else {
            self.last_valid_relative.as_ref()
        }
    }

    /// The corners of its ultrasound image relative to the reference, mm (pixel (0, 0)'s
    /// corner first, then along the first row, ...), while its relative pose is valid.
    pub fn ultrasound_corners_mm(&self) -> Option<[[f64; 3]; 4]> {
        let probe = self.ultrasound.as_ref()?;
        let pose = self.newest.as_ref().filter(|_| self.relative_valid)?;
        let r = &pose.reference.reference_from_tool;
        let reference_from_image =
            posebus_math::geometry::isometry_from_parts(&r.position_mm, &r.orientation_wxyz)
                * posebus_math::geometry::isometry_from_parts(
                    &probe.probe_from_image.position_mm,
                    &probe.probe_from_image.orientation_wxyz,
                );
        let [w, h] = probe.size_mm;
        Some(
            [[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]]
                .map(|[x, y]| (reference_from_image * nalgebra::Point3::new(x, y, 0.0)).into()),
        )
    }

    /// The tip drawn in the image, relative to the reference, mm.
    pub fn drawn_relative_tip_mm(&self) -> Option<[f64; 3]> {
        self.drawn_relative_pose()
            .map(|p| layout::tip_mm(&p.reference.reference_from_tool, self.tip_tool_mm))
    }

    /// The pose drawn: the newest while valid, else the last valid one (grey).
    pub fn drawn_pose(&self) -> Option<&FusedPose> {
        if self.state.is_valid() {
            self.newest.as_ref()
        } else {
            self.last_valid.as_ref()
        }
    }

    /// The tip drawn, tracker frame, mm.
    pub fn drawn_tip_mm(&self) -> Option<[f64; 3]> {
        self.drawn_pose()
            .map(|p| layout::tip_mm(&p.tracker_from_tool, self.tip_tool_mm))
    }
}

/// Everything one frame of the display shows.
pub struct Model {
    /// The tools, in the deployment's order.
    pub tools: Vec<ToolModel>,
    /// The ultrasound pane, if the deployment has a video device.
    pub video: Option<VideoPane>,
    /// The target point, mm: in the image's frame when an image is shown, else in the
    /// tracker frame.
    pub target_mm: Option<[f64; 3]>,
    /// The patient's image, if the deployment names one: loaded, or why not (yet).
    pub image: Option<Result<PatientImage, String>>,
    /// The display's clock at this frame.
    pub now_ns: u64,
    /// A line about the display itself (rate, render time), at the bottom of the panel.
    pub footer: String,
}

impl Model {
    /// The banner: a warning while a tool is not valid, else what has not arrived yet.
    pub fn banner(&self) -> Banner {
        let tools: Vec<(&str, ToolState, &str)> = self
            .tools
            .iter()
            .map(|t| (t.name.as_str(), t.state, t.service.as_str()))
            .collect();
        if let Some(Ok(image)) = &self.image {
            let reference = &image.registration.reference;
            let lost = self
                .in_image(reference)
                .find(|t| t.state.is_valid() && !t.relative_valid);
            if let Some(tool) = lost {
                let why = tool
                    .newest
                    .as_ref()
                    .and_then(|p| reference_words(p, self.now_ns))
                    .unwrap_or("stale");
                return Banner::Alert(format!("{}: {reference} {why}", tool.name));
            }
        }
        match Banner::of(&tools) {
            Banner::Clear => match &self.video {
                Some(v) if v.header.is_none() => {
                    Banner::Waiting(format!("waiting for {}", v.service))
                }
                _ => Banner::Clear,
            },
            other => other,
        }
    }
}

fn scalar(c: Bgr) -> Scalar {
    Scalar::new(f64::from(c.0), f64::from(c.1), f64::from(c.2), 0.0)
}

const FONT: i32 = imgproc::FONT_HERSHEY_SIMPLEX;

fn text(
    img: &mut Mat,
    s: &str,
    x: i32,
    y: i32,
    scale: f64,
    colour: Bgr,
    thickness: i32,
) -> opencv::Result<()> {
    imgproc::put_text(
        img,
        s,
        Point::new(x, y),
        FONT,
        scale,
        scalar(colour),
        thickness,
        imgproc::LINE_AA,
        false,
    )
}

fn line(
    img: &mut Mat,
    a: (i32, i32),
    b: (i32, i32),
    colour: Bgr,
    thickness: i32,
) -> opencv::Result<()> {
    imgproc::line(
        img,
        Point::new(a.0, a.1),
        Point::new(b.0, b.1),
        scalar(colour),
        thickness,
        imgproc::LINE_8,
        0,
    )
}

fn circle(
    img: &mut Mat,
    c: (i32, i32),
    radius: i32,
    colour: Bgr,
    thickness: i32,
) -> opencv::Result<()> {
    imgproc::circle(
        img,
        Point::new(c.0, c.1),
        radius,
        scalar(colour),
        thickness,
        imgproc::LINE_8,
        0,
    )
}

fn rect(r: PixelRect) -> Rect {
    Rect::new(r.x, r.y, r.width, r.height)
}

impl Model {
    /// The tools drawn in the image: those tracked relative to its registration's reference.
    pub fn in_image<'a>(&'a self, reference: &'a str) -> impl Iterator<Item = &'a ToolModel> {
        self.tools
            .iter()
            .filter(move |t| t.reference.as_deref() == Some(reference))
    }

    /// The screen-frame point the image's slices go through: the tip of the first tool
    /// drawn in it (its last valid place when it is not valid), else the image's centre.
    pub fn slice_point(&self, image: &PatientImage) -> [f64; 3] {
        let tip = self
            .in_image(&image.registration.reference)
            .find_map(ToolModel::drawn_relative_tip_mm);
        match tip {
            Some(tip) => image.screen_of_reference_point(tip),
            None => {
                let (min, max) = image.volume.bounds_mm();
                image.screen_of_model_point([0, 1, 2].map(|r| (min[r] + max[r]) / 2.0))
            }
        }
    }
}

/// Draws [`Model`]s onto a canvas of [`CANVAS_WIDTH`] x [`CANVAS_HEIGHT`] BGR pixels.
pub struct Renderer {
    layout: Layout,
    canvas: Mat,
    /// A view is drawn here, then copied into its cell: drawing never spills into a
    /// neighbour.
    scratch: Mat,
    /// Each view's slice of the image, and the screen-frame point it goes through.
    slices: [Option<([f64; 3], Mat)>; 3],
}

impl Renderer {
    /// A renderer for `layout`.
    ///
    /// # Errors
    /// OpenCV's, if the canvas cannot be allocated.
    pub fn new(layout: Layout) -> opencv::Result<Self> {
        let canvas = Mat::new_rows_cols_with_default(
            CANVAS_HEIGHT,
            CANVAS_WIDTH,
            opencv::core::CV_8UC3,
            scalar(colours::BACKGROUND),
        )?;
        Ok(Self {
            layout,
            canvas,
            scratch: Mat::default(),
            slices: [None, None, None],
        })
    }

    /// The layout drawn.
    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    /// Draws one frame and returns the canvas.
    ///
    /// # Errors
    /// OpenCV's drawing errors.
    pub fn render(&mut self, model: &Model) -> opencv::Result<&Mat> {
        self.canvas
            .set_to(&scalar(colours::BACKGROUND), &opencv::core::no_array())?;
        for (n, view) in View::ALL.into_iter().enumerate() {
            match &model.image {
                None => self.draw_view(view, model)?,
                Some(Ok(image)) => self.draw_image_view(n, view, model, image)?,
                Some(Err(why)) => self.draw_missing_image(view, why)?,
            }
        }
        self.draw_video(model)?;
        self.draw_panel(model)?;
        self.draw_banner(&model.banner())?;
        Ok(&self.canvas)
    }

    fn draw_view(&mut self, view: View, model: &Model) -> opencv::Result<()> {
        let layout = &self.layout;
        let cell = layout.cell(view);
        // Draw in canvas coordinates on a cell-sized scratch image shifted by the cell's
        // origin: everything outside the cell is cut off.
        let (ox, oy) = (cell.x, cell.y);
        let at = |p: (i32, i32)| (p.0 - ox, p.1 - oy);
        let project = |p: [f64; 3]| at(layout.project_px(view, p));
        clear(&mut self.scratch, cell)?;
        let img = &mut self.scratch;
        let plot = layout.plot(view);
        let local = PixelRect {
            x: plot.x - ox,
            y: plot.y - oy,
            ..plot
        };
        let (h_lines, v_lines) = layout.grid_lines(view);
        let (h, v) = view.axes();
        for value in h_lines {
            let x = layout.project(view, axis_point(h, value))[0].round() as i32 - ox;
            line(
                img,
                (x, local.y),
                (x, local.y + local.height),
                colours::GRID,
                1,
            )?;
        }
        for value in v_lines {
            let y = layout.project(view, axis_point(v, value))[1].round() as i32 - oy;
            line(
                img,
                (local.x, y),
                (local.x + local.width, y),
                colours::GRID,
                1,
            )?;
        }
        imgproc::rectangle(
            img,
            rect(local),
            scalar(colours::OUTLINE),
            1,
            imgproc::LINE_8,
            0,
        )?;
        text(img, view.title(), 8, 18, 0.5, colours::DIM_TEXT, 1)?;
        text(
            img,
            &format!("grid {} mm", layout.grid_step_mm(view)),
            cell.width - 100,
            18,
            0.45,
            colours::DIM_TEXT,
            1,
        )?;

        if let Some(target) = model.target_mm {
            draw_target(img, project(target))?;
        }

        for tool in &model.tools {
            let Some(pose) = tool.drawn_pose() else {
                continue;
            };
            let tip_mm = layout::tip_mm(&pose.tracker_from_tool, tool.tip_tool_mm);
            let tip = project(tip_mm);
            let axis_end = project(layout::axis_end_mm(
                &pose.tracker_from_tool,
                tool.tip_tool_mm,
                AXIS_LENGTH_MM,
            ));
            let look = if tool.state.is_valid() {
                let trail = tool.trail.points(model.now_ns).map(project).collect();
                Look::Current {
                    colour: tool.state.tool_colour(),
                    trail,
                }
            } else {
                Look::NotCurrent(format!("{} {}", tool.name, tool.state.words()))
            };
            draw_tool(
                img,
                &tool.name,
                tip,
                axis_end,
                &look,
                model.target_mm.map(project),
            )?;
        }
        let mut roi = Mat::roi_mut(&mut self.canvas, rect(cell))?;
        self.scratch.copy_to(&mut roi)?;
        Ok(())
    }

    /// A view of the patient's image: the slice through the tip, the tools tracked relative
    /// to the image's reference, their trails and the target.
    fn draw_image_view(
        &mut self,
        n: usize,
        view: View,
        model: &Model,
        image: &PatientImage,
    ) -> opencv::Result<()> {
        let cell = self.layout.cell(view);
        let plot = self.layout.plot(view);
        let through = model.slice_point(image);
        // A slice is cut again when the point it goes through has moved off its plane by a
        // quarter of a voxel.
        let (h, v) = view.axes();
        let fixed = 3 - h - v;
        let tolerance = image
            .volume
            .spacing_mm()
            .iter()
            .copied()
            .fold(f64::INFINITY, f64::min)
            / 4.0;
        let stale = match &self.slices[n] {
            Some((at, _)) => (at[fixed] - through[fixed]).abs() > tolerance,
            None => true,
        };
        if stale {
            self.slices[n] = Some((through, image.slice(&self.layout, view, through)?));
        }
        clear(&mut self.scratch, cell)?;
        let (ox, oy) = (cell.x, cell.y);
        let layout = &self.layout;
        let project = |p: [f64; 3]| {
            let (x, y) = layout.project_px(view, p);
            (x - ox, y - oy)
        };
        let img = &mut self.scratch;
        let local = PixelRect {
            x: plot.x - ox,
            y: plot.y - oy,
            ..plot
        };
        if let Some((_, slice)) = &self.slices[n] {
            let mut roi = Mat::roi_mut(img, rect(local))?;
            slice.copy_to(&mut roi)?;
        }
        imgproc::rectangle(
            img,
            rect(local),
            scalar(colours::OUTLINE),
            1,
            imgproc::LINE_8,
            0,
        )?;
        text(img, image::title(view), 8, 18, 0.5, colours::DIM_TEXT, 1)?;
        // Where the slice is: the model-frame coordinate of its plane.
        let plane = image::plane_words(view, through);
        text(
            img,
            &plane,
            cell.width - 130,
            18,
            0.45,
            colours::DIM_TEXT,
            1,
        )?;

        let target = model.target_mm.map(|t| image.screen_of_model_point(t));
        if let Some(target) = target {
            draw_target(img, project(target))?;
        }
        for tool in model.in_image(&image.registration.reference) {
            let Some(pose) = tool.drawn_relative_pose() else {
                continue;
            };
            let relative = &pose.reference.reference_from_tool;
            let tip = project(
                image.screen_of_reference_point(layout::tip_mm(relative, tool.tip_tool_mm)),
            );
            let axis_end = project(image.screen_of_reference_point(layout::axis_end_mm(
                relative,
                tool.tip_tool_mm,
                AXIS_LENGTH_MM,
            )));
            let look = if tool.relative_valid && tool.state.is_valid() {
                let trail = (tool.relative_trail.points(model.now_ns))
                    .map(|p| project(image.screen_of_reference_point(p)))
                    .collect();
                Look::Current {
                    colour: tool.state.tool_colour(),
                    trail,
                }
            } else {
                // Not current: where it was last known relative to the patient, in grey.
                let why = (tool.newest.as_ref())
                    .and_then(|p| reference_words(p, model.now_ns))
                    .unwrap_or("stale");
                Look::NotCurrent(format!("{} {}", tool.name, why.to_uppercase()))
            };
            // A tracked probe's ultrasound image: its outline, seen along the view's
            // axis, under the tool.
            if let Some(corners) = tool.ultrasound_corners_mm() {
                let outline: Vector<Point> = corners
                    .iter()
                    .map(|c| {
                        let (x, y) = project(image.screen_of_reference_point(*c));
                        Point::new(x, y)
                    })
                    .collect();
                imgproc::polylines(
                    img,
                    &outline,
                    true,
                    scalar(colours::ULTRASOUND),
                    1,
                    imgproc::LINE_8,
                    0,
                )?;
            }
            draw_tool(img, &tool.name, tip, axis_end, &look, target.map(project))?;
        }
        let mut roi = Mat::roi_mut(&mut self.canvas, rect(cell))?;
        self.scratch.copy_to(&mut roi)?;
        Ok(())
    }

    /// A view while the image is not shown: what the display waits for, or what is wrong.
    fn draw_missing_image(&mut self, view: View, why: &str) -> opencv::Result<()> {
        let cell = self.layout.cell(view);
        let img = &mut self.canvas;
        framed(img, cell, image::title(view))?;
        // The reason, wrapped to the cell.
        let mut y = cell.y + cell.height / 2 - 20;
        for chunk in wrap(why, 52) {
            text(img, &chunk, cell.x + 12, y, 0.45, colours::ALERT, 1)?;
            y += 18;
        }
        Ok(())
    }

    fn draw_video(&mut self, model: &Model) -> opencv::Result<()> {
        let cell = self.layout.ultrasound;
        let img = &mut self.canvas;
        let Some(video) = &model.video else {
            return framed(img, cell, "no ultrasound device");
        };
        imgproc::rectangle(
            img,
            rect(cell),
            scalar(colours::GRID),
            1,
            imgproc::LINE_8,
            0,
        )?;
        let title = match &video.header {
            None => format!("ultrasound: waiting for {}", video.service),
            Some(h) => format!(
                "ultrasound {}: {} x {}, frame {}, age {}",
                video.device,
                h.width,
                h.height,
                h.stamp.device_frame,
                duration_words(model.now_ns.saturating_sub(h.stamp.t_meas_ns))
            ),
        };
        text(
            img,
            &title,
            cell.x + 8,
            cell.y + 18,
            0.5,
            colours::DIM_TEXT,
            1,
        )?;
        if let Some(why) = &video.unsupported {
            text(
                img,
                &format!("unsupported frame: {why}"),
                cell.x + 16,
                cell.y + cell.height / 2,
                0.55,
                colours::ALERT,
                1,
            )?;
        } else if let Some((image, placed)) = video.image() {
            let mut roi = Mat::roi_mut(img, rect(placed))?;
            image.copy_to(&mut roi)?;
        }
        Ok(())
    }

    fn draw_panel(&mut self, model: &Model) -> opencv::Result<()> {
        let panel = self.layout.panel;
        let img = &mut self.canvas;
        let x = panel.x + 14;
        let mut y = panel.y + 28;
        for tool in &model.tools {
            text(img, &tool.name, x, y, 0.7, colours::TEXT, 1)?;
            // Where its data comes from, unless it is a live device.
            if let Some(source) = tool.newest.as_ref().and_then(non_live_source) {
                text(img, &source, x + 150, y, 0.5, colours::PARTIAL, 1)?;
            }
            y += 30;
            let state = tool.state;
            text(
                img,
                &state.words().to_uppercase(),
                x,
                y,
                0.8,
                state.colour(),
                2,
            )?;
            y += 24;
            let (details, target, em) = match &tool.newest {
                None => (
                    format!("waiting for {}", tool.service),
                    None,
                    EmLevel::of(&FusedPose::EMPTY, tool.has_coil),
                ),
                Some(p) => (
                    detail(p, model.now_ns),
                    // A distance only from a pose that may be acted on.
                    model
                        .target_mm
                        .filter(|_| state.is_valid())
                        .and_then(|target| {
                            match &model.image {
                                // In the image: from the tip relative to the patient, valid now.
                                Some(Ok(image)) => tool
                                    .drawn_relative_tip_mm()
                                    .filter(|_| tool.relative_valid)
                                    .map(|tip| {
                                        let at = image.model_from_reference
                                            * nalgebra::Point3::from(tip);
                                        layout::distance_mm(at.into(), target)
                                    }),
                                _ => tool
                                    .drawn_tip_mm()
                                    .map(|tip| layout::distance_mm(tip, target)),
                            }
                        }),
                    EmLevel::of(p, tool.has_coil),
                ),
            };
            // Two lines when long (the reference's part on the second): the panel is narrow.
            for line in wrap_at_comma(&details, 34) {
                text(img, &line, x, y, 0.5, colours::DIM_TEXT, 1)?;
                y += 22;
            }
            if model.target_mm.is_some() {
                let words = match target {
                    Some(d) => format!("tip to target {d:.1} mm"),
                    None => "tip to target --".to_string(),
                };
                text(img, &words, x, y, 0.55, colours::TEXT, 1)?;
                y += 22;
            }
            let em_words = match (em, &tool.newest) {
                (EmLevel::Low | EmLevel::Elevated | EmLevel::High, Some(p)) => format!(
                    "EM distortion {} {:.1} mm {:.1} deg",
                    em.words(),
                    p.em_discrepancy_mm,
                    p.em_discrepancy_rad.to_degrees()
                ),
                _ => format!("EM distortion: {}", em.words()),
            };
            // The indicator of a pose that is not valid is history: never in a live colour.
            let em_colour = if state.is_valid() {
                em.colour()
            } else {
                colours::DIM_TEXT
            };
            text(img, &em_words, x, y, 0.5, em_colour, 1)?;
            y += 22;
            if tool.newest.is_some() && tool.publishers == 0 {
                text(img, "fusion not publishing", x, y, 0.5, colours::ALERT, 1)?;
                y += 22;
            }
            y += 16;
        }
        if let Some(image) = &model.image {
            let lines = match image {
                Ok(image) => [
                    format!("image registered to {}", image.registration.reference),
                    format!(
                        "FRE {:.2} mm, {} landmarks",
                        image.registration.fre_mm, image.registration.landmarks
                    ),
                ],
                Err(_) => [
                    "image: not shown".to_string(),
                    "(see the views)".to_string(),
                ],
            };
            for (k, line) in lines.iter().enumerate() {
                let at = panel.y + panel.height - 62 + 22 * k as i32;
                text(img, line, x, at, 0.5, colours::TEXT, 1)?;
            }
        }
        text(
            img,
            &model.footer,
            x,
            panel.y + panel.height - 14,
            0.45,
            colours::DIM_TEXT,
            1,
        )?;
        Ok(())
    }

    fn draw_banner(&mut self, banner: &Banner) -> opencv::Result<()> {
        let area = self.layout.banner;
        let img = &mut self.canvas;
        let (background, words) = match banner {
            Banner::Clear => (colours::BACKGROUND, "all tools tracked".to_string()),
            Banner::Waiting(w) => (colours::WAITING, w.to_uppercase()),
            Banner::Alert(w) => (colours::ALERT, w.to_uppercase()),
        };
        imgproc::rectangle(
            img,
            rect(area),
            scalar(background),
            imgproc::FILLED,
            imgproc::LINE_8,
            0,
        )?;
        let (scale, colour) = match banner {
            Banner::Clear => (0.7, colours::DIM_TEXT),
            _ => (1.0, colours::TEXT),
        };
        text(img, &words, area.x + 16, area.y + 38, scale, colour, 2)
    }
}

/// A cell's outline and its title at the top left.
fn framed(img: &mut Mat, cell: PixelRect, title: &str) -> opencv::Result<()> {
    imgproc::rectangle(
        img,
        rect(cell),
        scalar(colours::GRID),
        1,
        imgproc::LINE_8,
        0,
    )?;
    text(
        img,
        title,
        cell.x + 8,
        cell.y + 18,
        0.5,
        colours::DIM_TEXT,
        1,
    )
}

/// The target's mark at `c` (view pixels): a cross in a circle.
fn draw_target(img: &mut Mat, c: (i32, i32)) -> opencv::Result<()> {
    line(img, (c.0 - 10, c.1), (c.0 + 10, c.1), colours::TARGET, 1)?;
    line(img, (c.0, c.1 - 10), (c.0, c.1 + 10), colours::TARGET, 1)?;
    circle(img, c, 5, colours::TARGET, 1)
}

/// How a tool is drawn.
enum Look {
    /// Valid now: in its state's colour, with its trail (view pixels).
    Current { colour: Bgr, trail: Vec<(i32, i32)> },
    /// Not valid now: grey and hollow where it was last known, with these words beside it.
    NotCurrent(String),
}

/// Draws one tool at `tip` (view pixels), its axis towards `axis_end`: a current tool as a
/// disc in its colour with its trail and a dashed line to the target, one that is not as a
/// grey ring with its words in the alert colour.
fn draw_tool(
    img: &mut Mat,
    name: &str,
    tip: (i32, i32),
    axis_end: (i32, i32),
    look: &Look,
    target: Option<(i32, i32)>,
) -> opencv::Result<()> {
    match look {
        Look::Current { colour, trail } => {
            if trail.len() > 1 {
                let points: Vector<Point> = trail.iter().map(|&(x, y)| Point::new(x, y)).collect();
                imgproc::polylines(
                    img,
                    &points,
                    false,
                    scalar(colour.dimmed(70)),
                    2,
                    imgproc::LINE_8,
                    0,
                )?;
            }
            if let Some(target) = target {
                dashed(img, tip, target, colours::TARGET)?;
            }
            line(img, tip, axis_end, *colour, 2)?;
            circle(img, tip, TIP_RADIUS_PX, *colour, imgproc::FILLED)?;
            text(img, name, tip.0 + 10, tip.1 - 8, 0.5, *colour, 1)
        }
        Look::NotCurrent(words) => {
            let grey = colours::NOT_TRACKED_TOOL;
            let ring = TIP_RADIUS_PX + 2;
            if let Some(start) = leave_circle(tip, axis_end, ring + 1) {
                line(img, start, axis_end, grey, 1)?;
            }
            circle(img, tip, ring, grey, 2)?;
            text(img, words, tip.0 + 12, tip.1 - 8, 0.5, colours::ALERT, 1)
        }
    }
}

/// Makes `img` a cell-sized canvas of the background colour.
fn clear(img: &mut Mat, cell: PixelRect) -> opencv::Result<()> {
    if img.rows() == cell.height && img.cols() == cell.width {
        img.set_to(&scalar(colours::BACKGROUND), &opencv::core::no_array())?;
    } else {
        *img = Mat::new_rows_cols_with_default(
            cell.height,
            cell.width,
            opencv::core::CV_8UC3,
            scalar(colours::BACKGROUND),
        )?;
    }
    Ok(())
}

/// `words` cut after a comma into lines of at most `width` characters where it is longer.
fn wrap_at_comma(words: &str, width: usize) -> Vec<String> {
    let mut lines: Vec<String> = Vec::new();
    for part in words.split_inclusive(", ") {
        match lines.last_mut() {
            Some(last) if last.len() + part.len() <= width => last.push_str(part),
            _ => lines.push(part.to_string()),
        }
    }
    lines
        .iter()
        .map(|l| l.trim_end_matches(", ").to_string())
        .collect()
}

/// `words` cut into lines of at most `width` characters, at spaces where it can.
fn wrap(words: &str, width: usize) -> Vec<String> {
    let mut lines: Vec<String> = Vec::new();
    for word in words.split(' ') {
        match lines.last_mut() {
            Some(last) if last.len() + 1 + word.len() <= width => {
                last.push(' ');
                last.push_str(word);
            }
            _ => lines.push(word.chars().take(width).collect()),
        }
    }
    lines
}

/// A point with `value` on `axis` and 0 elsewhere (for grid lines).
fn axis_point(axis: usize, value: f64) -> [f64; 3] {
    let mut p = [0.0; 3];
    p[axis] = value;
    p
}

/// Where the segment from `centre` to `end` leaves the circle of `radius` around `centre`;
/// `None` if `end` lies inside it.
fn leave_circle(centre: (i32, i32), end: (i32, i32), radius: i32) -> Option<(i32, i32)> {
    let (dx, dy) = (f64::from(end.0 - centre.0), f64::from(end.1 - centre.1));
    let length = dx.hypot(dy);
    if length <= f64::from(radius) {
        return None;
    }
    let t = f64::from(radius) / length;
    Some((
        centre.0 + (dx * t).round() as i32,
        centre.1 + (dy * t).round() as i32,
    ))
}

/// A dashed line from `a` to `b`: 6-pixel dashes, 6-pixel gaps.
fn dashed(img: &mut Mat, a: (i32, i32), b: (i32, i32), colour: Bgr) -> opencv::Result<()> {
    let (dx, dy) = (f64::from(b.0 - a.0), f64::from(b.1 - a.1));
    let length = dx.hypot(dy);
    if !(1.0..=10_000.0).contains(&length) {
        return Ok(());
    }
    let dashes = (length / 12.0).ceil() as i32;
    for k in 0..dashes {
        let s = f64::from(k) * 12.0 / length;
        let e = ((f64::from(k) * 12.0 + 6.0) / length).min(1.0);
        let p = |t: f64| (a.0 + (dx * t).round() as i32, a.1 + (dy * t).round() as i32);
        line(img, p(s), p(e), colour, 1)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use posebus_shm_schema::{Pose, status};

    fn deployment() -> posebus_config::Deployment {
        posebus_config::Deployment::embedded_default()
    }

    fn pose(now: u64, position_mm: [f64; 3]) -> FusedPose {
        let mut p = FusedPose::EMPTY;
        p.status = status::FULL_OPTICAL;
        p.valid = 1;
        p.t_meas_ns = now - 5_000_000;
        p.t_pose_ns = now;
        p.valid_for_ns = 50_000_000;
        p.markers_used = 4;
        p.markers_total = 4;
        p.tracker_from_tool = Pose {
            position_mm,
            orientation_wxyz: [1.0, 0.0, 0.0, 0.0],
        };
        p
    }

    fn pixel(img: &Mat, (x, y): (i32, i32)) -> Bgr {
        let v = img.at_2d::<opencv::core::Vec3b>(y, x).unwrap();
        Bgr(v[0], v[1], v[2])
    }

    fn count(img: &Mat, area: PixelRect, colour: Bgr) -> usize {
        let mut n = 0;
        for y in area.y..area.y + area.height {
            for x in area.x..area.x + area.width {
                n += usize::from(pixel(img, (x, y)) == colour);
            }
        }
        n
    }

    /// The not-tracked grey pixels within 10 px of `(x, y)`: a stale tool's ring.
    fn grey_ring_at(img: &Mat, (x, y): (i32, i32)) -> usize {
        let around = PixelRect {
            x: x - 10,
            y: y - 10,
            width: 21,
            height: 21,
        };
        count(img, around, colours::NOT_TRACKED_TOOL)
    }

    fn model(tool: ToolModel, now: u64) -> Model {
        Model {
            tools: vec![tool],
            video: None,
            target_mm: Some([40.0, -60.0, -1480.0]),
            image: None,
            now_ns: now,
            footer: String::new(),
        }
    }

    #[test]
    fn a_tracked_tool_is_drawn_at_its_projected_tip_and_a_stale_one_in_grey() {
        let d = deployment();
        let display = d.display.clone().unwrap();
        let mut renderer = Renderer::new(Layout::for_display(&display)).unwrap();
        let mut tool = ToolModel::new(&d.tools[0], Trail::for_rate(1.5, 60.0));
        let now = 100_000_000_000;
        let p = pose(now, [30.0, 20.0, -1450.0]);
        tool.update(Some(p), 1, now);
        assert_eq!(tool.state, ToolState::Tracked);
        let tip = tool.drawn_tip_mm().unwrap();
        assert!(layout::distance_mm(tip, [30.0, -80.0, -1450.0]) < 1e-9);
        let m = model(tool.clone(), now);
        let img = renderer.render(&m).unwrap().clone();
        for view in View::ALL {
            let at = renderer.layout().project_px(view, tip);
            assert_eq!(pixel(&img, at), colours::TRACKED, "{view:?}");
            let cell = renderer.layout().cell(view);
            assert!(count(&img, cell, colours::TRACKED) > 50);
        }
        assert_eq!(count(&img, renderer.layout().banner, colours::ALERT), 0);

        // 100 ms later nothing new arrived: stale by the display's clock.
        let later = now + 100_000_000;
        tool.update(Some(p), 1, later);
        assert_eq!(tool.state, ToolState::Stale);
        assert!(tool.trail.is_empty());
        let img = renderer.render(&model(tool, later)).unwrap().clone();
        for view in View::ALL {
            let cell = renderer.layout().cell(view);
            assert_eq!(count(&img, cell, colours::TRACKED), 0, "{view:?}");
            assert_eq!(count(&img, cell, colours::ULTRASOUND), 0, "{view:?}");
            let (x, y) = renderer.layout().project_px(view, tip);
            // A ring where the disc was, empty inside.
            let centre = pixel(&img, (x, y));
            assert!(
                centre == colours::BACKGROUND || centre == colours::GRID,
                "hollow: {centre:?}"
            );
            assert!(grey_ring_at(&img, (x, y)) > 20, "{view:?}");
        }
        assert!(count(&img, renderer.layout().banner, colours::ALERT) > 10_000);
    }

    #[test]
    fn the_banner_waits_for_the_video_once_the_tools_are_tracked() {
        let d = deployment();
        let mut tool = ToolModel::new(&d.tools[0], Trail::for_rate(1.5, 60.0));
        let now = 100_000_000_000;
        let mut m = model(tool.clone(), now);
        assert_eq!(
            m.banner(),
            Banner::Waiting("waiting for posebus/fused/pointer".into())
        );
        tool.update(Some(pose(now, [0.0, 0.0, -1500.0])), 1, now);
        m.tools = vec![tool];
        m.video = Some(VideoPane::new("us", "posebus/us/frames"));
        assert_eq!(
            m.banner(),
            Banner::Waiting("waiting for posebus/us/frames".into())
        );
    }

    #[test]
    fn a_tool_far_outside_the_volume_does_not_spill_into_other_cells() {
        let d = deployment();
        let display = d.display.clone().unwrap();
        let mut renderer = Renderer::new(Layout::for_display(&display)).unwrap();
        let mut tool = ToolModel::new(&d.tools[0], Trail::for_rate(1.5, 60.0));
        let now = 100_000_000_000;
        tool.update(Some(pose(now, [1e9, -1e9, 1e9])), 1, now);
        let mut m = model(tool, now);
        m.target_mm = None;
        let img = renderer.render(&m).unwrap().clone();
        let l = renderer.layout();
        for area in [l.ultrasound, l.banner] {
            assert_eq!(count(&img, area, colours::TRACKED), 0);
        }
    }

    /// A 41 x 41 x 41 volume of 2 mm voxels, grey 0 to 80 along x, placed on the patient
    /// reference 100 mm along its x axis.
    fn patient_image() -> PatientImage {
        use posebus_config::registration_file::{FilePose, RegistrationFile};
        let voxels = (0..41 * 41 * 41).map(|n| (n % 41) as f32 * 2.0).collect();
        let volume =
            posebus_seqfile::volume::Volume::new([41; 3], [2.0; 3], [-40.0; 3], voxels).unwrap();
        let registration = RegistrationFile {
            reference: "patient".into(),
            fre_mm: 0.4,
            landmarks: 6,
            reference_from_model: FilePose {
                position_mm: [100.0, 0.0, 0.0],
                orientation_wxyz: [1.0, 0.0, 0.0, 0.0],
            },
        };
        PatientImage::new(volume, registration, Some(80.0), Some(40.0))
    }

    #[test]
    fn in_the_image_a_tool_is_drawn_relative_to_its_reference_and_never_as_current_without_it() {
        let d = deployment();
        let image = patient_image();
        let mut renderer = Renderer::new(image.layout()).unwrap();
        let mut tool = ToolModel::new(&d.tools[0], Trail::for_rate(1.5, 60.0));
        assert_eq!(tool.reference.as_deref(), Some("patient"));
        // A probe: its 40 x 30 mm image in the plane z = 0 of the tool, beside the tip.
        tool.ultrasound = Some(posebus_config::ProbeImage {
            device: "us".into(),
            probe_from_image: posebus_config::PoseConfig {
                position_mm: [-20.0, -110.0, 0.0],
                orientation_wxyz: [1.0, 0.0, 0.0, 0.0],
            },
            size_mm: [40.0, 30.0],
        });
        let now = 100_000_000_000;
        // Far from the image in the tracker frame: only the relative pose counts.
        let mut p = pose(now, [5000.0, 5000.0, 5000.0]);
        p.reference.reference = posebus_shm_schema::Name::new("patient").unwrap();
        p.reference.valid = 1;
        p.reference.t_meas_ns = p.t_meas_ns;
        // The tip (0, -100, 0 on the tool) at (110, 5, -7) on the reference: model (10, 5, -7).
        p.reference.reference_from_tool = Pose {
            position_mm: [110.0, 105.0, -7.0],
            orientation_wxyz: [1.0, 0.0, 0.0, 0.0],
        };
        tool.update(Some(p), 1, now);
        let mut m = model(tool.clone(), now);
        m.target_mm = None;
        m.image = Some(Ok(image));
        let Some(Ok(image)) = &m.image else {
            unreachable!()
        };
        let tip = image.screen_of_model_point([10.0, 5.0, -7.0]);
        let img = renderer.render(&m).unwrap().clone();
        for view in View::ALL {
            let at = renderer.layout().project_px(view, tip);
            assert_eq!(pixel(&img, at), colours::TRACKED, "{view:?}");
        }
        // The image's outline: its corners (model (-10, -5, -7) to (30, 25, -7)) in every
        // view (seen edge-on in two).
        for view in View::ALL {
            let corner = image.screen_of_model_point([-10.0, -5.0, -7.0]);
            let (x, y) = renderer.layout().project_px(view, corner);
            let around = PixelRect {
                x: x - 1,
                y: y - 1,
                width: 3,
                height: 3,
            };
            assert!(count(&img, around, colours::ULTRASOUND) > 0, "{view:?}");
        }
        // The slices go through the tip: in the sagittal view (a plane of constant x) every
        // pixel of the image shows x = 10 mm: grey (10 + 40) / 80.
        let plot = renderer.layout().plot(View::Sagittal);
        let corner = pixel(&img, (plot.x + 3, plot.y + 3));
        assert_eq!(corner, Bgr(159, 159, 159), "{corner:?}");
        assert_eq!(m.banner(), Banner::Clear);

        // The reference lost: the tool is still tracked, but not drawn as current in the
        // image, and the banner says why.
        p.reference.valid = 0;
        p.reference.status = posebus_shm_schema::reference_status::REFERENCE_INVALID;
        tool.update(Some(p), 1, now);
        assert_eq!(tool.state, ToolState::Tracked);
        m.tools = vec![tool];
        let img = renderer.render(&m).unwrap().clone();
        for view in View::ALL {
            let cell = renderer.layout().cell(view);
            assert_eq!(count(&img, cell, colours::TRACKED), 0, "{view:?}");
            assert_eq!(count(&img, cell, colours::ULTRASOUND), 0, "{view:?}");
            let (x, y) = renderer.layout().project_px(view, tip);
            assert!(grey_ring_at(&img, (x, y)) > 20, "{view:?}");
        }
        assert_eq!(
            m.banner(),
            Banner::Alert("pointer: patient reference lost".into())
        );
    }
}
