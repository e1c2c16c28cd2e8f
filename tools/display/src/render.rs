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

use crate::layout::{self, CANVAS_HEIGHT, CANVAS_WIDTH, Layout, PixelRect, View};
use crate::status::{Banner, Bgr, EmLevel, ToolState, colours, detail, duration_words};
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
            trail,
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
    /// The target point, tracker frame, mm.
    pub target_mm: Option<[f64; 3]>,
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

/// Draws [`Model`]s onto a canvas of [`CANVAS_WIDTH`] x [`CANVAS_HEIGHT`] BGR pixels.
pub struct Renderer {
    layout: Layout,
    canvas: Mat,
    /// A view is drawn here, then copied into its cell: drawing never spills into a
    /// neighbour.
    scratch: Mat,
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
        for view in View::ALL {
            self.draw_view(view, model)?;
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
        let img = &mut self.scratch;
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
            let c = project(target);
            line(img, (c.0 - 10, c.1), (c.0 + 10, c.1), colours::TARGET, 1)?;
            line(img, (c.0, c.1 - 10), (c.0, c.1 + 10), colours::TARGET, 1)?;
            circle(img, c, 5, colours::TARGET, 1)?;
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
            if tool.state.is_valid() {
                let colour = tool.state.tool_colour();
                let trail: Vector<Point> = tool
                    .trail
                    .points(model.now_ns)
                    .map(|p| {
                        let (x, y) = project(p);
                        Point::new(x, y)
                    })
                    .collect();
                if trail.len() > 1 {
                    imgproc::polylines(
                        img,
                        &trail,
                        false,
                        scalar(colour.dimmed(70)),
                        2,
                        imgproc::LINE_8,
                        0,
                    )?;
                }
                if let Some(target) = model.target_mm {
                    dashed(img, tip, project(target), colours::TARGET)?;
                }
                line(img, tip, axis_end, colour, 2)?;
                circle(img, tip, TIP_RADIUS_PX, colour, imgproc::FILLED)?;
                text(img, &tool.name, tip.0 + 10, tip.1 - 8, 0.5, colour, 1)?;
            } else {
                let grey = colours::NOT_TRACKED_TOOL;
                let ring = TIP_RADIUS_PX + 2;
                if let Some(start) = leave_circle(tip, axis_end, ring + 1) {
                    line(img, start, axis_end, grey, 1)?;
                }
                circle(img, tip, ring, grey, 2)?;
                text(
                    img,
                    &format!("{} {}", tool.name, tool.state.words()),
                    tip.0 + 12,
                    tip.1 - 8,
                    0.5,
                    colours::ALERT,
                    1,
                )?;
            }
        }
        let mut roi = Mat::roi_mut(&mut self.canvas, rect(cell))?;
        self.scratch.copy_to(&mut roi)?;
        Ok(())
    }

    fn draw_video(&mut self, model: &Model) -> opencv::Result<()> {
        let cell = self.layout.ultrasound;
        let img = &mut self.canvas;
        imgproc::rectangle(
            img,
            rect(cell),
            scalar(colours::GRID),
            1,
            imgproc::LINE_8,
            0,
        )?;
        let Some(video) = &model.video else {
            text(
                img,
                "no ultrasound device",
                cell.x + 8,
                cell.y + 18,
                0.5,
                colours::DIM_TEXT,
                1,
            )?;
            return Ok(());
        };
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
                    match (state.is_valid(), model.target_mm, tool.drawn_tip_mm()) {
                        (true, Some(target), Some(tip)) => Some(layout::distance_mm(tip, target)),
                        _ => None,
                    },
                    EmLevel::of(p, tool.has_coil),
                ),
            };
            text(img, &details, x, y, 0.5, colours::DIM_TEXT, 1)?;
            y += 22;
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

    fn model(tool: ToolModel, now: u64) -> Model {
        Model {
            tools: vec![tool],
            video: None,
            target_mm: Some([40.0, -60.0, -1480.0]),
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
            let (x, y) = renderer.layout().project_px(view, tip);
            // A ring where the disc was, empty inside.
            let centre = pixel(&img, (x, y));
            assert!(
                centre == colours::BACKGROUND || centre == colours::GRID,
                "hollow: {centre:?}"
            );
            let ring = PixelRect {
                x: x - 10,
                y: y - 10,
                width: 21,
                height: 21,
            };
            assert!(
                count(&img, ring, colours::NOT_TRACKED_TOOL) > 20,
                "{view:?}"
            );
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
}
