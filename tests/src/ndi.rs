//! Deployments with emulated NDI devices, for the driver's tests and benchmark.

use std::path::PathBuf;

/// The geometry of every test tool (tool frame, mm).
pub const MARKERS: [[f64; 3]; 4] = [
    [0.0, 0.0, 0.0],
    [0.0, 50.0, 0.0],
    [25.0, 100.0, 0.0],
    [-25.0, 135.0, 10.0],
];

/// The real NDI tool definitions in the shared data.
pub fn rom(name: &str) -> String {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/data/plus")
        .join(name)
        .canonicalize()
        .unwrap_or_else(|e| panic!("{name}: {e}"))
        .display()
        .to_string()
}

/// The marker geometry of a tool of [`deployment`]: its tool definition's, or [`MARKERS`].
pub fn geometry(rom: Option<&str>) -> Vec<[f64; 3]> {
    match rom {
        Some(path) => {
            let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{path}: {e}"));
            posebus_ndi_capi::rom::RomContents::read(&bytes)
                .unwrap_or_else(|e| panic!("{path}: {e}"))
                .markers_mm
                .iter()
                .map(|m| m.map(f64::from))
                .collect()
        }
        None => MARKERS.to_vec(),
    }
}

/// What the generated deployment holds.
pub struct Setup<'a> {
    /// Line rate of the optical tracker.
    pub optical_baud: u32,
    /// The optical tracker on Ethernet instead: its TCP port on the loopback address
    /// (`optical_baud` is then unused).
    pub optical_tcp_port: Option<u16>,
    /// The optical tracker's frame rate (60 Hz; a Vega XT up to 400).
    pub optical_rate_hz: f64,
    /// Line rate of the Aurora.
    pub em_baud: u32,
    /// `bx` or `tx`.
    pub reply: &'a str,
    /// Tools: name, rom file (passive) or none (wired), moving (seen) or not.
    pub tools: Vec<(&'a str, Option<String>, bool)>,
    /// Hide marker 2 of `pointer` for 0.5 s every 2 s.
    pub occlusion: bool,
}

impl Default for Setup<'_> {
    fn default() -> Self {
        Self {
            optical_baud: 230_400,
            optical_tcp_port: None,
            optical_rate_hz: 60.0,
            em_baud: 115_200,
            reply: "bx",
            tools: vec![("pointer", None, true)],
            occlusion: true,
        }
    }
}

/// A deployment with an emulated optical tracker (`polaris`, `vega`, `vega-xt`, `lyra`) and
/// an emulated Aurora at relative ports (under the namespace's runtime directory), or the
/// optical tracker on a TCP port of the loopback address.
pub fn deployment(model: &str, setup: &Setup) -> String {
    let optical_link = match setup.optical_tcp_port {
        Some(port) => format!("host = \"127.0.0.1\"\ntcp_port = {port}"),
        None => format!("port = \"optical-link\"\nbaud = {}", setup.optical_baud),
    };
    let mut text = format!(
        r#"
[[devices]]
name = "optical"
kind = "optical"
driver = "ndi"
rate_hz = {}
latency_ms = 2
[devices.ndi]
{optical_link}
reply = "{}"
reply_timeout_ms = 300
[devices.sim]
model = "{model}"
noise_mm = [0.2, 0.2, 0.3]

[[devices]]
name = "em"
kind = "em"
driver = "ndi"
rate_hz = 40
latency_ms = 3
[devices.ndi]
port = "em-link"
baud = {}
reply = "{}"
reply_timeout_ms = 300
[devices.sim]
model = "aurora"
noise_mm = [0.4, 0.4, 0.4]
noise_deg = 0.2
"#,
        setup.optical_rate_hz, setup.reply, setup.em_baud, setup.reply
    );
    for (name, rom, _) in &setup.tools {
        text += &format!(
            "\n[[tools]]\nname = \"{name}\"\noptical_device = \"optical\"\nem_device = \"em\"\nem_sensor = \"{name}-coil\"\n"
        );
        // A passive tool's markers come from its tool definition.
        match rom {
            Some(rom) => text += &format!("rom = \"{rom}\"\n"),
            None => text += &format!("markers_mm = {MARKERS:?}\n"),
        }
    }
    text += "\n[scene]\nseed = 3\noptical_from_em = { position_mm = [0, 0, -1200], orientation_wxyz = [1, 0, 0, 0] }\n";
    for (k, (name, _, moving)) in setup.tools.iter().enumerate() {
        if *moving {
            text += &format!(
                "\n[[scene.tools]]\ntool = \"{name}\"\ntrajectory = \"circles\"\nperiod_s = 6\namplitude_mm = 80\ncenter_mm = [{}, 0, -1500]\ntool_from_coil = {{ position_mm = [0, 20, -10], orientation_wxyz = [1, 0, 0, 0] }}\n",
                k as f64 * 150.0 - 150.0
            );
        }
    }
    if setup.occlusion {
        text += "\n[[scene.occlusions]]\ntool = \"pointer\"\nstart_s = 1\nduration_s = 0.5\nevery_s = 2\nhidden = [2]\n";
    }
    text
}
