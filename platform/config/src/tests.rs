use super::*;

fn resolve(text: &str) -> Result<Deployment, ConfigError> {
    Deployment::from_toml(text, "test.toml")
}

fn minimal() -> String {
    r#"
[[devices]]
name = "optical"
kind = "optical"
driver = "sim"

[[tools]]
name = "pointer"
optical_device = "optical"
markers_mm = [[0, 0, 0], [0, 50, 0], [25, 100, 0]]

[scene]
"#
    .to_string()
}

#[test]
fn the_embedded_default_resolves() {
    let d = Deployment::embedded_default();
    assert_eq!(d.engine.period_ns, 1_000_000);
    assert_eq!(d.engine.valid_for_ns, 50_000_000);
    assert_eq!(d.devices.len(), 3);
    assert_eq!(d.device("em").unwrap().latency_ns, 8_000_000);
    assert_eq!(d.device("us").unwrap().kind, DeviceKind::Ultrasound);
    assert_eq!(d.tools[0].em.as_ref().unwrap().sensor, "pointer-coil");
    assert_eq!(d.robot_loops[0].name, "robot-loop");
    let scene = d.scene.unwrap();
    assert_eq!(scene.occlusions[1].hidden_mask, 0b1111);
    assert_eq!(scene.tools[0].trajectory, TrajectoryKind::EightShaped);
}

#[test]
fn defaults_fill_what_the_file_leaves_out() {
    let d = resolve(&minimal()).unwrap();
    assert_eq!(d.engine.period_ns, 1_000_000);
    assert_eq!(d.devices[0].rate_hz, 60.0);
    assert_eq!(d.tools[0].marker_sigma_mm, [0.25; 3]);
}

#[test]
fn marker_noise_is_per_axis_from_the_tool_or_its_tracker() {
    let on_tool = minimal().replace(
        "markers_mm = [[0, 0, 0], [0, 50, 0], [25, 100, 0]]",
        "markers_mm = [[0, 0, 0], [0, 50, 0], [25, 100, 0]]\nmarker_sigma_mm = [0.2, 0.2, 0.4]",
    );
    assert_eq!(
        resolve(&on_tool).unwrap().tools[0].marker_sigma_mm,
        [0.2, 0.2, 0.4]
    );
    let one = on_tool.replace("[0.2, 0.2, 0.4]", "0.3");
    assert_eq!(resolve(&one).unwrap().tools[0].marker_sigma_mm, [0.3; 3]);
    // The tracker's, for the tools that give none; a tool's own wins.
    let on_device = minimal().replace(
        "driver = \"sim\"\n",
        "driver = \"sim\"\nmarker_sigma_mm = [0.25, 0.25, 0.5]\n",
    );
    let d = resolve(&on_device).unwrap();
    assert_eq!(d.devices[0].marker_sigma_mm, Some([0.25, 0.25, 0.5]));
    assert_eq!(d.tools[0].marker_sigma_mm, [0.25, 0.25, 0.5]);
    let both = on_device.replace(
        "markers_mm = [[0, 0, 0], [0, 50, 0], [25, 100, 0]]",
        "markers_mm = [[0, 0, 0], [0, 50, 0], [25, 100, 0]]\nmarker_sigma_mm = 0.1",
    );
    assert_eq!(resolve(&both).unwrap().tools[0].marker_sigma_mm, [0.1; 3]);
    for bad in [
        "[0.2, 0.2]",
        "[0.2, -0.2, 0.3]",
        "0",
        "[0.2, 0.2, nan]",
        "\"big\"",
    ] {
        let text = on_tool.replace("[0.2, 0.2, 0.4]", bad);
        let err = resolve(&text).unwrap_err().to_string();
        assert!(err.contains("marker_sigma_mm"), "{bad}: {err}");
    }
    let on_em = format!(
        "{}\n[[devices]]\nname = \"em\"\nkind = \"em\"\ndriver = \"sim\"\nmarker_sigma_mm = 0.3\n",
        minimal().replace("[scene]\n", "")
    );
    let err = resolve(&format!("{on_em}[scene]\n"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("is for optical devices"), "{err}");
}

#[test]
fn syntax_errors_name_line_and_column() {
    let err = resolve("[engine]\nrate_hz = = 3\n").unwrap_err();
    let ConfigError::At { line, column, .. } = err else {
        panic!("{err}")
    };
    assert_eq!((line, column), (2, 11));
}

#[test]
fn unknown_keys_are_refused_with_their_location() {
    let text = format!("{}\n[engine]\nrate_hz = 500\nrat_hz = 3\n", minimal());
    let line = text.lines().position(|l| l.starts_with("rat_hz")).unwrap() + 1;
    let err = resolve(&text).unwrap_err().to_string();
    assert!(
        err.starts_with(&format!("test.toml:{line}:1: unknown field `rat_hz`")),
        "{err}"
    );
}

#[test]
fn bad_values_are_refused_not_clamped() {
    let cases = [
        (
            "[engine]\nvalid_for_ms = 0\n",
            "engine.valid_for_ms must be positive",
        ),
        (
            "[engine.realtime]\nfifo_priority = 120\n",
            "fifo_priority must be 1..=99",
        ),
        (
            "[[robot_loops]]\ntool = \"stylus\"\n",
            "\"stylus\" is not a tool",
        ),
    ];
    for (extra, expected) in cases {
        let err = resolve(&format!("{}{extra}", minimal()))
            .unwrap_err()
            .to_string();
        assert!(err.contains(expected), "{err}");
    }
}

#[test]
fn collinear_or_too_few_markers_are_refused() {
    let collinear = minimal().replace("[25, 100, 0]", "[0, 100, 0]");
    assert!(
        resolve(&collinear)
            .unwrap_err()
            .to_string()
            .contains("collinear")
    );
    let two = minimal().replace(", [25, 100, 0]", "");
    assert!(
        resolve(&two)
            .unwrap_err()
            .to_string()
            .contains("3 to 8 markers")
    );
}

#[test]
fn references_must_exist_and_have_the_right_kind() {
    let wrong = minimal().replace("optical_device = \"optical\"", "optical_device = \"nope\"");
    let line = wrong.lines().position(|l| l.contains("nope")).unwrap() + 1;
    let err = resolve(&wrong).unwrap_err().to_string();
    assert!(err.starts_with(&format!("test.toml:{line}:18:")), "{err}");
    let em_as_optical = format!(
        "{}\n[[devices]]\nname = \"em\"\nkind = \"em\"\ndriver = \"sim\"\n",
        minimal()
    )
    .replace("optical_device = \"optical\"", "optical_device = \"em\"");
    assert!(
        resolve(&em_as_optical)
            .unwrap_err()
            .to_string()
            .contains("not an optical device")
    );
}

#[test]
fn a_simulated_device_needs_a_scene() {
    let text = minimal().replace("[scene]", "");
    assert!(
        resolve(&text)
            .unwrap_err()
            .to_string()
            .contains("no [scene]")
    );
}

#[test]
fn occlusion_masks_and_periods() {
    let text = format!(
        "{}\n[[scene.occlusions]]\ntool = \"pointer\"\nstart_s = 1\nduration_s = 0.5\nevery_s = 2\nhidden = [0, 2]\n",
        minimal()
    );
    let d = resolve(&text).unwrap();
    let o = d.scene.unwrap().occlusions[0];
    assert_eq!(o.hidden_mask, 0b101);
    assert!(!o.active_at(0.9) && o.active_at(1.2) && !o.active_at(1.6) && o.active_at(3.1));
    let bad = text.replace("hidden = [0, 2]", "hidden = [7]");
    assert!(
        resolve(&bad)
            .unwrap_err()
            .to_string()
            .contains("hidden must be")
    );
}

fn with_calibration_file(name: &str, contents: &str) -> (std::path::PathBuf, String) {
    let dir =
        std::env::temp_dir().join(format!("posebus-config-test-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("calibration.toml"), contents).unwrap();
    let deployment = format!(
        "{}\n[[devices]]\nname = \"em\"\nkind = \"em\"\ndriver = \"sim\"\n",
        minimal().replace(
            "markers_mm = [[0, 0, 0], [0, 50, 0], [25, 100, 0]]",
            "markers_mm = [[0, 0, 0], [0, 50, 0], [25, 100, 0]]\nem_device = \"em\"\nem_sensor = \"coil\"\n[tools.em_calibration]\nfile = \"calibration.toml\"\n"
        )
    );
    let path = dir.join("deployment.toml");
    std::fs::write(&path, &deployment).unwrap();
    (path, deployment)
}

const IDENTITY_ROW_MAJOR: &str = "[1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]";

#[test]
fn a_calibration_file_next_to_the_deployment_is_loaded() {
    let x = "[1, 0, 0, 5, 0, 1, 0, 20, 0, 0, 1, -10, 0, 0, 0, 1]";
    let file = format!(
        "tool = \"pointer\"\nx = {x}\ny = {IDENTITY_ROW_MAJOR}\nrms_mm = 0.6\nrms_deg = 0.3\nstations_used = 12\nstations_rejected = 1\n"
    );
    let (path, _) = with_calibration_file("ok", &file);
    let d = Deployment::load(&path).unwrap();
    let cal = d.tools[0].em.as_ref().unwrap().calibration.unwrap();
    assert_eq!(cal.tool_from_coil.position_mm, [5.0, 20.0, -10.0]);
    assert!(
        (cal.calibration_sigma_mm - 0.6 / 3f64.sqrt()).abs() < 1e-12,
        "residual RMS per axis"
    );
}

#[test]
fn an_inconsistent_calibration_file_is_refused_with_its_location() {
    let sheared = "[1, 0.2, 0, 5, 0, 1, 0, 20, 0, 0, 1, -10, 0, 0, 0, 1]";
    let cases = [
        (
            format!(
                "x = {sheared}\ny = {IDENTITY_ROW_MAJOR}\nrms_mm = 0.6\nrms_deg = 0.3\nstations_used = 12\nstations_rejected = 0\n"
            ),
            "x is not a rigid transform",
        ),
        (
            format!(
                "tool = \"stylus\"\nx = {IDENTITY_ROW_MAJOR}\ny = {IDENTITY_ROW_MAJOR}\nrms_mm = 0.6\nrms_deg = 0.3\nstations_used = 12\nstations_rejected = 0\n"
            ),
            "for tool \"stylus\"",
        ),
        (
            format!(
                "x = [1, 0, 0]\ny = {IDENTITY_ROW_MAJOR}\nrms_mm = 0.6\nrms_deg = 0.3\nstations_used = 12\nstations_rejected = 0\n"
            ),
            "not 16",
        ),
        ("x = [".to_string(), "calibration.toml:1:"),
    ];
    for (i, (contents, expected)) in cases.iter().enumerate() {
        let (path, deployment) = with_calibration_file(&format!("bad{i}"), contents);
        let line = deployment
            .lines()
            .position(|l| l.starts_with("file ="))
            .unwrap()
            + 1;
        let err = Deployment::load(&path).unwrap_err().to_string();
        assert!(err.contains(&format!("deployment.toml:{line}:")), "{err}");
        assert!(err.contains(expected), "{err}");
    }
    let (path, _) = with_calibration_file("missing", "");
    std::fs::remove_file(path.parent().unwrap().join("calibration.toml")).unwrap();
    assert!(
        Deployment::load(&path)
            .unwrap_err()
            .to_string()
            .contains("calibration.toml")
    );
}

fn ndi_device(ndi: &str, sim: &str) -> String {
    format!(
        r#"
[[devices]]
name = "optical"
kind = "optical"
driver = "ndi"
[devices.ndi]
{ndi}
{sim}

[[tools]]
name = "pointer"
optical_device = "optical"
markers_mm = [[0, 0, 0], [0, 50, 0], [25, 100, 0]]
"#
    )
}

#[test]
fn an_ndi_device_resolves_with_defaults_and_an_emulation_model() {
    let d = resolve(&ndi_device(
        "port = \"/dev/ttyUSB0\"",
        "[devices.sim]\nmodel = \"vega\"",
    ))
    .unwrap();
    let device = &d.devices[0];
    let Driver::Ndi(ndi) = &device.driver else {
        panic!("{:?}", device.driver)
    };
    assert_eq!(
        ndi.link,
        NdiLink::Serial {
            port: PathBuf::from("/dev/ttyUSB0"),
            baud: 115_200
        }
    );
    assert_eq!((ndi.reply, ndi.marker_positions), (NdiReply::Bx, true));
    assert_eq!(ndi.realtime.fifo_priority, Some(60));
    assert_eq!(
        device.sim.as_ref().unwrap().emulate,
        Some(EmulatedModel::Ndi(NdiModel::Vega))
    );
    assert_eq!(d.emulated_devices().count(), 1);
    assert!(!d.has_simulated_devices());
    // A relative port lives in the namespace's runtime directory.
    let d = resolve(&ndi_device("port = \"polaris\"", "")).unwrap();
    let Driver::Ndi(ndi) = &d.devices[0].driver else {
        unreachable!()
    };
    assert_eq!(
        ndi.link,
        NdiLink::Serial {
            port: runtime_dir().join("polaris"),
            baud: 115_200
        }
    );
    assert!(d.devices[0].sim.is_none());
}

#[test]
fn an_ndi_device_on_ethernet_names_a_host_and_the_capi_port_defaults_to_8765() {
    for (table, host, port) in [
        ("host = \"P9-12345.local\"", "P9-12345.local", 8765),
        (
            "host = \"192.168.1.20\"\ntcp_port = 9000",
            "192.168.1.20",
            9000,
        ),
        ("host = \"::1\"", "::1", 8765),
        (
            "host = \"moxa-nport.example.org.\"",
            "moxa-nport.example.org.",
            8765,
        ),
    ] {
        let d = resolve(&ndi_device(table, "")).unwrap();
        let Driver::Ndi(ndi) = &d.devices[0].driver else {
            unreachable!()
        };
        assert_eq!(
            ndi.link,
            NdiLink::Tcp {
                host: host.into(),
                port
            },
            "{table}"
        );
    }
}

#[test]
fn bad_ndi_settings_are_refused_with_what_to_use_instead() {
    let cases = [
        (
            ndi_device("port = \"/dev/ttyS0\"\nbaud = 14400", ""),
            "Linux cannot set it",
        ),
        (
            ndi_device("port = \"/dev/ttyS0\"\nbaud = 12345", ""),
            "must be one of",
        ),
        (
            ndi_device("port = \"/dev/ttyS0\"\nreply = \"gx\"", ""),
            "unknown variant `gx`, expected one of `bx`, `tx`, `bx2`, `stream`",
        ),
        (ndi_device("port = \"\"", ""), "must not be empty"),
        (
            ndi_device(
                "port = \"/dev/ttyS0\"",
                "[devices.sim]\nmodel = \"vega-xt\"",
            )
            .replace("driver = \"ndi\"", "driver = \"ndi\"\nrate_hz = 500"),
            "\"vega-xt\" tracks at up to 400 Hz, the device says rate_hz = 500",
        ),
        (
            ndi_device("port = \"/dev/ttyS0\"\nhost = \"P9-1.local\"", ""),
            "has both port (a serial line) and host (a TCP connection): give one",
        ),
        (
            ndi_device("reply = \"bx\"", ""),
            "needs port = \"/dev/ttyUSB0\" (a serial line) or host",
        ),
        (
            ndi_device("host = \"P9-1.local\"\nbaud = 115200", ""),
            "baud is for a serial port",
        ),
        (
            ndi_device("port = \"/dev/ttyS0\"\ntcp_port = 8765", ""),
            "tcp_port is for a device with a host",
        ),
        (
            ndi_device("host = \"P9-1.local\"\ntcp_port = 70000", ""),
            "tcp_port must be between 1 and 65535",
        ),
        (
            ndi_device("host = \"P9 12345.local\"", ""),
            "is neither an address nor a host name",
        ),
        (
            ndi_device("host = \"\"", ""),
            "is neither an address nor a host name",
        ),
        (
            ndi_device("host = \"tcp://10.0.0.2:8765\"", ""),
            "is neither an address nor a host name",
        ),
        (
            ndi_device("port = \"/dev/ttyS0\"", "[devices.sim]\nmodel = \"aurora\""),
            "does not measure what kind says",
        ),
        (
            ndi_device(
                "port = \"/dev/ttyS0\"",
                "[devices.sim]\nmodel = \"spectra\"",
            ),
            "devices[0].sim.model \"spectra\" is unknown (known: polaris, vega, vega-xt, lyra, aurora, mti-300)",
        ),
        (
            ndi_device("port = \"/dev/ttyS0\"\nbauds = 9600", ""),
            "unknown field",
        ),
        (
            minimal().replace("driver = \"sim\"", "driver = \"ndi\""),
            "no [devices.ndi] table",
        ),
        (
            format!(
                "{}rom = \"no-such-tool.rom\"\n",
                ndi_device("port = \"/dev/ttyS0\"", "")
            ),
            "no-such-tool.rom",
        ),
    ];
    for (text, expected) in cases {
        let err = resolve(&text).unwrap_err().to_string();
        assert!(err.contains(expected), "{expected:?} not in {err}");
        assert!(err.starts_with("test.toml:"), "{err}");
    }
}

fn video_device(us: &str) -> String {
    format!(
        r#"
[[devices]]
name = "us"
kind = "ultrasound"
driver = "us"
latency_ms = 38.5
[devices.us]
{us}
"#
    )
}

#[test]
fn a_video_device_resolves_with_defaults() {
    let d = resolve(&video_device("source = \"v4l2:/dev/video0\"")).unwrap();
    let device = &d.devices[0];
    assert_eq!((device.rate_hz, device.latency_ns), (25.0, 38_500_000));
    let Driver::Us(us) = &device.driver else {
        panic!("{:?}", device.driver)
    };
    assert_eq!(us.source, VideoSource::V4l2(PathBuf::from("/dev/video0")));
    assert_eq!(
        (us.width, us.height, us.format),
        (720, 576, PixelFormat::Gray8)
    );
    assert!(!d.has_simulated_devices());
    let d = resolve(&video_device(
        "source = \"synthetic\"\nwidth = 1920\nheight = 1080\nformat = \"bgr\"\nspacing_mm = [0.1, 0.12]",
    ))
    .unwrap();
    let Driver::Us(us) = &d.devices[0].driver else {
        unreachable!()
    };
    assert_eq!(
        (us.source.clone(), us.format),
        (VideoSource::Synthetic, PixelFormat::Bgr8)
    );
    assert_eq!(us.spacing_mm, [0.1, 0.12]);
}

#[test]
fn bad_video_settings_are_refused_with_what_to_use_instead() {
    let cases = [
        (video_device("source = \"camera\""), "is unknown"),
        (
            video_device("source = \"file:/no/such/video.mkv\""),
            "no video file",
        ),
        (
            video_device("source = \"synthetic\"\nloop = true"),
            "for file sources",
        ),
        (
            video_device("source = \"synthetic\"\nwidth = 0"),
            "between 1 and 8192",
        ),
        (
            video_device("source = \"synthetic\"\nheight = 9000"),
            "between 1 and 8192",
        ),
        (
            video_device("source = \"synthetic\"\nformat = \"rgb16\""),
            "unknown variant `rgb16`, expected `gray` or `bgr`",
        ),
        (
            video_device("source = \"synthetic\"\nspacing_mm = [0.1]"),
            "two non-negative",
        ),
        (
            video_device("source = \"synthetic\"\nfps = 30"),
            "unknown field",
        ),
        (
            video_device("source = \"synthetic\"").replace("driver = \"us\"", "driver = \"sim\""),
            "goes with driver = \"us\"",
        ),
        (
            video_device("").replace("[devices.us]\n", ""),
            "no [devices.us] table",
        ),
        (
            minimal().replace("driver = \"sim\"", "driver = \"us\""),
            "goes with driver = \"us\"",
        ),
    ];
    for (text, expected) in cases {
        let err = resolve(&text).unwrap_err().to_string();
        assert!(err.contains(expected), "{expected:?} not in {err}");
    }
}

#[test]
fn an_igtl_server_resolves_with_defaults_and_bad_ports_are_refused() {
    let d = resolve(&format!("{}\n[igtl]\n", minimal())).unwrap();
    assert_eq!(
        d.igtl,
        Some(IgtlServer {
            bind: "127.0.0.1".into(),
            port: 18944,
            rate_hz: 60.0,
            max_clients: 16,
        })
    );
    assert!(resolve(&minimal()).unwrap().igtl.is_none());
    let capped = resolve(&format!("{}\n[igtl]\nmax_clients = 2\n", minimal())).unwrap();
    assert_eq!(capped.igtl.unwrap().max_clients, 2);
    for bad in ["0", "-3", "5000"] {
        let err = resolve(&format!("{}\n[igtl]\nmax_clients = {bad}\n", minimal()))
            .unwrap_err()
            .to_string();
        assert!(err.contains("between 1 and 1024"), "{bad}: {err}");
    }
    let err = resolve(&format!("{}\n[igtl]\nport = 70000\n", minimal()))
        .unwrap_err()
        .to_string();
    assert!(err.contains("between 1 and 65535"), "{err}");
}

#[test]
fn a_bridge_resolves_with_loopback_defaults_and_bad_names_and_locators_are_refused() {
    let d = resolve(&format!("{}\n[bridge]\nname = \"theatre\"\n", minimal())).unwrap();
    assert_eq!(
        d.bridge,
        Some(Bridge {
            enabled: true,
            name: "theatre".into(),
            mode: BridgeMode::Peer,
            listen: vec!["tcp/127.0.0.1:7447".into()],
            connect: vec![],
            export: vec![BridgeExport::Fused],
            import: vec![],
            clock_exchange_hz: 20.0,
        })
    );
    assert!(resolve(&minimal()).unwrap().bridge.is_none());
    let full = resolve(&format!(
        "{}\n[bridge]\nname = \"robot-cell\"\nmode = \"client\"\nlisten = []\n\
         connect = [\"tcp/10.0.0.2:7447\"]\nexport = [\"fused\", \"stats\", \"fused\"]\n\
         import = [\"theatre\"]\nclock_exchange_hz = 5\n",
        minimal()
    ))
    .unwrap()
    .bridge
    .unwrap();
    assert_eq!(full.mode, BridgeMode::Client);
    assert!(full.listen.is_empty());
    assert_eq!(full.export, [BridgeExport::Fused, BridgeExport::Stats]);
    assert_eq!(full.import, ["theatre"]);
    for (table, expected) in [
        ("", "missing field `name`"),
        ("name = \"a/b\"", "bridge.name \"a/b\" must be"),
        ("name = \"\"", "bridge.name \"\" must be"),
        ("name = \"t\"\nmode = \"router\"", "bridge.mode must be"),
        ("name = \"t\"\nmode = \"client\"", "needs bridge.connect"),
        (
            "name = \"t\"\nlisten = [\"udp/1.2.3.4:7447\"]",
            "not a TCP locator",
        ),
        (
            "name = \"t\"\nconnect = [\"tcp/host\"]",
            "not a TCP locator",
        ),
        ("name = \"t\"\nexport = [\"frames\"]", "the streams are"),
        ("name = \"t\"\nimport = [\"t\"]", "this deployment itself"),
        ("name = \"t\"\nimport = [\"u\", \"u\"]", "twice"),
        (
            "name = \"t\"\nimport = [\"u*\"]",
            "bridge.import: \"u*\" must be",
        ),
        ("name = \"t\"\nclock_exchange_hz = 0", "clock_exchange_hz"),
    ] {
        let err = resolve(&format!("{}\n[bridge]\n{table}\n", minimal()))
            .unwrap_err()
            .to_string();
        assert!(err.contains(expected), "{table}: {err}");
    }
}

#[test]
fn a_display_resolves_with_defaults_and_the_default_deployment_has_one() {
    let d = resolve(&format!("{}\n[display]\n", minimal())).unwrap();
    assert_eq!(d.display, Some(NavigationDisplay::default()));
    assert!(resolve(&minimal()).unwrap().display.is_none());
    let embedded = Deployment::embedded_default().display.unwrap();
    assert!(embedded.enabled);
    assert_eq!(embedded.rate_hz, 60.0);
    // The phantom's image, in the run-time directory where the simulator writes it, and a
    // target planned in it.
    assert_eq!(embedded.target_mm, Some([40.0, 0.0, -30.0]));
    let image = embedded.image.unwrap();
    assert_eq!(image.volume, runtime_dir().join("phantom.mha"));
    assert_eq!(
        image.registration,
        runtime_dir().join("phantom-registration.toml")
    );
    assert_eq!((image.window, image.level), (Some(800.0), Some(200.0)));
    let scene = Deployment::embedded_default().scene.unwrap();
    let phantom = scene.phantom.unwrap();
    assert_eq!(phantom.reference, "patient");
    assert_eq!(phantom.volume, image.volume);
    assert_eq!(phantom.registration, image.registration);
    assert_eq!(
        Deployment::embedded_default().tools[0].tip_mm,
        Some([0.0, -100.0, 0.0])
    );
    // A file's relative paths are beside it.
    let dir = std::env::temp_dir().join(format!("posebus-display-image-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("deployment.toml");
    std::fs::write(
        &file,
        format!("{}\n[display]\nimage = \"ct.nrrd\"\nregistration = \"/abs/reg.toml\"\nwindow = 400\nlevel = 40\n", minimal()),
    )
    .unwrap();
    let image = Deployment::load(&file)
        .unwrap()
        .display
        .unwrap()
        .image
        .unwrap();
    assert_eq!(image.volume, dir.join("ct.nrrd"));
    assert_eq!(image.registration, PathBuf::from("/abs/reg.toml"));
    assert_eq!((image.window, image.level), (Some(400.0), Some(40.0)));
    let _ = std::fs::remove_dir_all(&dir);
    let off = resolve(&format!(
        "{}\n[display]\nenabled = false\nrate_hz = 30\ntarget_mm = [1, 2, 3]\n",
        minimal()
    ))
    .unwrap()
    .display
    .unwrap();
    assert!(!off.enabled);
    assert_eq!((off.rate_hz, off.target_mm), (30.0, Some([1.0, 2.0, 3.0])));
}

#[test]
fn bad_display_settings_are_refused_with_their_location() {
    let cases = [
        (
            "rate_hz = 0",
            "display.rate_hz must be positive and at most 240 Hz",
        ),
        ("rate_hz = -60", "display.rate_hz must be positive"),
        ("rate_hz = nan", "display.rate_hz must be positive"),
        ("rate_hz = 1000", "at most 240 Hz"),
        (
            "target_mm = [1, 2]",
            "display.target_mm must be three finite numbers",
        ),
        (
            "target_mm = [1, nan, 2]",
            "display.target_mm must be three finite numbers",
        ),
        ("trail_s = -1", "display.trail_s must be between 0 and 10 s"),
        (
            "volume_min_mm = [0, 0, 0]\nvolume_max_mm = [100, 0.5, 100]",
            "display.volume_max_mm must exceed display.volume_min_mm",
        ),
        ("frame_rate = 60", "unknown field `frame_rate`"),
        (
            "registration = \"reg.toml\"",
            "display.registration, window and level are for an image",
        ),
        (
            "image = \"ct.mha\"",
            "display.image needs display.registration",
        ),
        (
            "image = \"ct.mha\"\nregistration = \"r.toml\"\nwindow = 0",
            "display.window must be positive",
        ),
        (
            "registration = \"r.toml\"\nimage = \"\"",
            "display.image must not be empty",
        ),
    ];
    for (extra, expected) in cases {
        let text = format!("{}\n[display]\n{extra}\n", minimal());
        let err = resolve(&text).unwrap_err().to_string();
        assert!(err.contains(expected), "{expected:?} not in {err}");
        // The error points at the line of the bad value.
        let last = extra.lines().last().unwrap();
        let line = text.lines().position(|l| l == last).unwrap() + 1;
        assert!(err.starts_with(&format!("test.toml:{line}:")), "{err}");
    }
}

#[test]
fn a_tool_tip_must_be_three_finite_numbers() {
    let with_tip = minimal().replace(
        "markers_mm = [[0, 0, 0], [0, 50, 0], [25, 100, 0]]",
        "markers_mm = [[0, 0, 0], [0, 50, 0], [25, 100, 0]]\ntip_mm = [1, -150, 2]",
    );
    assert_eq!(
        resolve(&with_tip).unwrap().tools[0].tip_mm,
        Some([1.0, -150.0, 2.0])
    );
    assert_eq!(resolve(&minimal()).unwrap().tools[0].tip_mm, None);
    let err = resolve(&with_tip.replace("[1, -150, 2]", "[1, -150]"))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("tools[0].tip_mm must be three finite numbers"),
        "{err}"
    );
}

#[test]
fn a_monitor_reports_beside_the_file_or_in_the_temporary_folder() {
    let d = resolve(&format!("{}\n[monitor]\n", minimal())).unwrap();
    assert_eq!(
        d.monitor,
        Some(LatencyMonitor {
            enabled: true,
            report_dir: crate::runtime_dir().join("monitor"),
        })
    );
    assert!(resolve(&minimal()).unwrap().monitor.is_none());
    assert!(Deployment::embedded_default().monitor.unwrap().enabled);
    let off = resolve(&format!(
        "{}\n[monitor]\nenabled = false\nreport_dir = \"reports\"\n",
        minimal()
    ))
    .unwrap()
    .monitor
    .unwrap();
    assert!(!off.enabled);
    assert_eq!(off.report_dir, std::path::PathBuf::from("reports"));
    for (extra, expected) in [
        (
            "report_dir = \"  \"",
            "monitor.report_dir must not be empty",
        ),
        ("report_dir = 3", "invalid type"),
        ("every = 3", "unknown field `every`"),
    ] {
        let err = resolve(&format!("{}\n[monitor]\n{extra}\n", minimal()))
            .unwrap_err()
            .to_string();
        assert!(err.contains(expected), "{expected:?} not in {err}");
    }
}

#[test]
fn unknown_names_are_refused_at_their_line_and_column_with_the_known_ones() {
    let cases = [
        (
            minimal().replace("kind = \"optical\"", "kind = \"laser\""),
            "test.toml:4:8: unknown variant `laser`, expected one of `optical`, `em`, `ultrasound`",
        ),
        (
            minimal().replace("driver = \"sim\"", "driver = \"serial\""),
            "test.toml:5:10: unknown variant `serial`, expected one of `sim`, `ndi`, `us`",
        ),
        (
            format!("[engine]\nestimator = \"kalman\"\n{}", minimal()),
            "test.toml:2:13: unknown variant `kalman`, expected `ukf` or `closed-form`",
        ),
        (
            format!(
                "{}[[scene.tools]]\ntool = \"pointer\"\ntrajectory = \"zigzag\"\n",
                minimal()
            ),
            "unknown variant `zigzag`, expected one of `arcs`,",
        ),
    ];
    for (text, expected) in cases {
        let err = resolve(&text).unwrap_err().to_string();
        assert!(err.contains(expected), "{expected:?} not in {err}");
    }
}

#[test]
fn the_filter_tuning_defaults_to_the_math_defaults_and_the_default_file_states_them() {
    use posebus_math::tool_filter::defaults as math;
    let tuning = resolve(&minimal()).unwrap().engine.filter;
    let expected = FilterTuning {
        marker_gate: math::MARKER_GATE,
        pose_gate: math::POSE_GATE,
        optical_timeout_ns: math::OPTICAL_TIMEOUT_NS,
        initial_velocity_sigma_mm_s: math::INITIAL_VELOCITY_SIGMA_MM_S,
        initial_angular_velocity_sigma_rad_s: math::INITIAL_ANGULAR_VELOCITY_SIGMA_RAD_S,
        reset_position_sigma_mm: math::RESET_POSITION_SIGMA_MM,
        reset_after_rejected_frames: math::RESET_AFTER_REJECTED_FRAMES,
        rigid_rms_tolerance: math::RIGID_RMS_TOLERANCE,
        discrepancy_tau_s: math::DISCREPANCY_TAU_S,
        distortion_gain: math::DISTORTION_GAIN,
    };
    assert_eq!(tuning, expected);
    // The default deployment writes every key out, with the very same values.
    assert_eq!(Deployment::embedded_default().engine.filter, expected);
    let tuned = resolve(&format!(
        "[engine.filter]\noptical_timeout_ms = 100\ndistortion_gain = 0\n{}",
        minimal()
    ))
    .unwrap()
    .engine
    .filter;
    assert_eq!(
        (tuned.optical_timeout_ns, tuned.distortion_gain),
        (100_000_000, 0.0)
    );
    for (line, expected) in [
        (
            "marker_gate = -1",
            "test.toml:2:15: engine.filter.marker_gate must be positive",
        ),
        ("reset_after_rejected_frames = 0", "must be 1 to 1000"),
        ("distortion_gain = 200", "between 0 and 100"),
        ("optical_timeout = 100", "unknown field `optical_timeout`"),
    ] {
        let err = resolve(&format!("[engine.filter]\n{line}\n{}", minimal()))
            .unwrap_err()
            .to_string();
        assert!(err.contains(expected), "{expected:?} not in {err}");
    }
}

#[test]
fn liveness_and_supervision_have_documented_defaults_and_checked_values() {
    let d = resolve(&minimal()).unwrap();
    // 60 Hz optical without latency: five frame periods.
    assert_eq!(d.devices[0].silent_after_ns, 83_333_333);
    assert_eq!(d.tools[0].em_only_valid_ns, 1_000_000_000);
    assert_eq!(d.supervision, Supervision::default());
    // The default deployment writes the defaults out (87 ms: 4 ms latency + 5 periods).
    let default = Deployment::embedded_default();
    assert_eq!(
        default.device("optical").unwrap().silent_after_ns,
        87_000_000
    );
    assert_eq!(default.tools[0].em_only_valid_ns, 1_000_000_000);
    assert_eq!(default.supervision, Supervision::default());

    let tuned = resolve(&format!(
        "[supervision]\nhung_after_ms = 500\nstop_on_exit = [\"fusion\"]\n{}",
        minimal().replace("driver = \"sim\"", "driver = \"sim\"\nsilent_after_ms = 40")
    ))
    .unwrap();
    assert_eq!(tuned.supervision.hung_after_ns, 500_000_000);
    assert_eq!(tuned.supervision.stop_on_exit, ["fusion"]);
    assert_eq!(tuned.devices[0].silent_after_ns, 40_000_000);
    for (table, expected) in [
        (
            "[supervision]\nhung_after_ms = 0",
            "test.toml:2:17: supervision.hung_after_ms must be positive",
        ),
        (
            "[supervision]\nrestart_backoff_ms = 900\nrestart_backoff_max_ms = 100",
            "must be at least restart_backoff_ms",
        ),
        ("[supervision]\nrestart = true", "unknown field `restart`"),
    ] {
        let err = resolve(&format!("{table}\n{}", minimal()))
            .unwrap_err()
            .to_string();
        assert!(err.contains(expected), "{expected:?} not in {err}");
    }
    let err = resolve(&minimal().replace("markers_mm", "em_only_valid_ms = -1\nmarkers_mm"))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("tools[0].em_only_valid_ms must be between"),
        "{err}"
    );
}

#[test]
fn a_recorder_resolves_beside_the_file_and_bad_values_are_refused() {
    let d = resolve(&format!(
        "{}\n[recorder]\ndir = \"recordings\"\n",
        minimal()
    ))
    .unwrap();
    let recorder = d.recorder.unwrap();
    assert!(recorder.enabled);
    assert!(recorder.dir.ends_with("recordings"));
    assert_eq!(recorder.compression, "zstd");
    assert!(recorder.services.is_empty());
    assert!(resolve(&minimal()).unwrap().recorder.is_none());
    for (table, expected) in [
        ("dir = \" \"", "recorder.dir must not be empty"),
        (
            "dir = \"r\"\ncompression = \"gzip\"",
            "recorder.compression must be",
        ),
        ("dir = \"r\"\nservices = [\"\"]", "an empty pattern"),
        ("compression = \"lz4\"", "missing field `dir`"),
        ("dir = \"r\"\nrate = 3", "unknown field `rate`"),
    ] {
        let err = resolve(&format!("{}\n[recorder]\n{table}\n", minimal()))
            .unwrap_err()
            .to_string();
        assert!(err.contains(expected), "{expected:?} not in {err}");
    }
}

#[test]
fn a_robot_loop_acts_on_live_poses_unless_its_deployment_accepts_more() {
    use posebus_shm_schema::provenance;
    let text = |accept: &str| {
        format!(
            "{}\n[[robot_loops]]\ntool = \"pointer\"\n{accept}\n",
            minimal()
        )
    };
    let d = resolve(&text("")).unwrap();
    assert_eq!(d.robot_loops[0].accept_provenance, provenance::LIVE);
    let d = resolve(&text("accept = [\"live\", \"replay\"]")).unwrap();
    assert_eq!(
        d.robot_loops[0].accept_provenance,
        provenance::LIVE | provenance::REPLAY
    );
    let embedded = Deployment::embedded_default();
    assert_eq!(
        embedded.robot_loops[0].accept_provenance,
        provenance::LIVE | provenance::EMULATED | provenance::SIMULATED
    );
    for (accept, expected) in [
        ("accept = [\"video\"]", "is not a provenance"),
        ("accept = []", "accept is empty"),
    ] {
        let err = resolve(&text(accept)).unwrap_err().to_string();
        assert!(err.contains(expected), "{expected:?} not in {err}");
    }
}

/// A real tool definition of the shared data, or `None` (outside CI) when it is missing.
fn shared_rom(name: &str) -> Option<String> {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data/plus")
        .join(name);
    if path.is_file() {
        return Some(path.display().to_string());
    }
    assert!(
        std::env::var_os("CI").is_none(),
        "{}: CI needs the shared data",
        path.display()
    );
    eprintln!("SKIPPED: {} is missing", path.display());
    None
}

fn with_rom(rom: &str, markers: Option<&str>) -> String {
    let markers = markers.map_or(String::new(), |m| format!("markers_mm = {m}\n"));
    minimal().replace(
        "markers_mm = [[0, 0, 0], [0, 50, 0], [25, 100, 0]]\n",
        &format!("rom = \"{rom}\"\n{markers}"),
    )
}

#[test]
fn a_tool_with_a_rom_takes_its_markers_from_the_file_and_typed_ones_must_agree() {
    let Some(rom) = shared_rom("8700339.rom") else {
        return;
    };
    let d = resolve(&with_rom(&rom, None)).unwrap();
    assert_eq!(
        d.tools[0].markers_mm,
        [
            [0.0, 0.0, 0.0],
            [0.0, 28.59, 41.02],
            [0.0, 0.0, 88.0],
            [0.0, -44.32, 40.45]
        ]
        .map(|m| m.map(|v: f64| f64::from(v as f32)))
    );
    // The same geometry typed: accepted.
    let typed = "[[0, 0, 0], [0, 28.59, 41.02], [0, 0, 88], [0, -44.32, 40.45]]";
    assert!(resolve(&with_rom(&rom, Some(typed))).is_ok());
    // Another: refused, with both geometries in the message.
    let other = "[[0, 0, 0], [0, 28.59, 41.02], [0, 0, 88], [0, -44.32, 41.45]]";
    let error = resolve(&with_rom(&rom, Some(other)))
        .unwrap_err()
        .to_string();
    assert!(error.contains("disagree with the markers of"), "{error}");
    assert!(error.contains("[0, -44.32, 41.45]"), "{error}");
    assert!(
        error.contains("[0, -44.31999969482422, 40.45000076293945]"),
        "{error}"
    );
    // A count that differs.
    let three = "[[0, 0, 0], [0, 28.59, 41.02], [0, 0, 88]]";
    assert!(
        resolve(&with_rom(&rom, Some(three)))
            .unwrap_err()
            .to_string()
            .contains("disagree")
    );
}

#[test]
fn a_rom_whose_markers_lie_on_a_line_and_a_tool_without_geometry_are_refused() {
    if let Some(rom) = shared_rom("8700248.rom") {
        let error = resolve(&with_rom(&rom, None)).unwrap_err().to_string();
        assert!(error.contains("8700248.rom"), "{error}");
        assert!(error.contains("the markers are collinear"), "{error}");
    }
    let error =
        resolve(&minimal().replace("markers_mm = [[0, 0, 0], [0, 50, 0], [25, 100, 0]]\n", ""))
            .unwrap_err()
            .to_string();
    assert!(
        error.contains("needs markers_mm (the marker geometry, mm), or a rom to read it from"),
        "{error}"
    );
}

#[test]
fn tool_identities_are_8_hex_digit_serials_and_14_character_port_locations() {
    let with = |lines: &str| {
        minimal().replace(
            "name = \"pointer\"\n",
            &format!("name = \"pointer\"\n{lines}\n"),
        )
    };
    let d = resolve(&with(
        "serial = \"3a11f00c\"\nport_location = \"P9-001230020 \"",
    ))
    .unwrap();
    assert_eq!(
        d.tools[0].identity,
        ToolIdentity {
            serial: Some("3A11F00C".into()),
            port_location: Some("P9-001230020".into()),
        }
    );
    for (lines, error) in [
        (
            "serial = \"3A11F00\"",
            "tools[0].serial must be 8 hex digits",
        ),
        (
            "serial = \"3A11F00G\"",
            "tools[0].serial must be 8 hex digits",
        ),
        (
            "port_location = \"P9-00123002010000\"",
            "tools[0].port_location must be 1 to 14",
        ),
        (
            "port_location = \"  \"",
            "tools[0].port_location must be 1 to 14",
        ),
    ] {
        let e = resolve(&with(lines)).unwrap_err().to_string();
        assert!(e.contains(error), "{lines}: {e}");
    }
}

/// An Aurora and, when `with_optical`, a Polaris; `tool` appended as the deployment's tool.
fn em_deployment(with_optical: bool, tool: &str) -> String {
    let optical = if with_optical {
        "[[devices]]\nname = \"optical\"\nkind = \"optical\"\ndriver = \"sim\"\n"
    } else {
        ""
    };
    format!(
        "{optical}\n[[devices]]\nname = \"em\"\nkind = \"em\"\ndriver = \"sim\"\n\n[[tools]]\nname = \"needle\"\n{tool}\n[scene]\n\n[[scene.tools]]\ntool = \"needle\"\ntrajectory = \"circles\"\n"
    )
}

#[test]
fn an_em_only_tool_needs_no_optical_device_and_no_markers() {
    // An Aurora alone: the poses are in the field generator's frame (Y = X = identity).
    let d = resolve(&em_deployment(
        false,
        "em_device = \"em\"\nem_sensor = \"needle-coil\"\nem_dof = 5\n",
    ))
    .unwrap();
    let tool = &d.tools[0];
    assert!(tool.is_em_only() && tool.markers_mm.is_empty());
    let em = tool.em.as_ref().unwrap();
    assert!(em.five_dof);
    let calibration = em.calibration.unwrap();
    assert_eq!(calibration.tool_from_coil, PoseConfig::IDENTITY);
    assert_eq!(calibration.optical_from_em, PoseConfig::IDENTITY);
    // The simulated coil of an EM-only tool is its frame's origin.
    assert_eq!(
        d.scene.unwrap().tools[0].tool_from_coil,
        PoseConfig::IDENTITY
    );
    // Beside an optical device, with Y given inline: in the optical tracker's frame.
    let d = resolve(&em_deployment(
        true,
        "em_device = \"em\"\nem_sensor = \"needle-coil\"\nem_calibration = { optical_from_em = { position_mm = [0, 0, -1200], orientation_wxyz = [1, 0, 0, 0] } }\n",
    ))
    .unwrap();
    let em = d.tools[0].em.as_ref().unwrap();
    assert!(!em.five_dof);
    assert_eq!(
        em.calibration.unwrap().optical_from_em.position_mm,
        [0.0, 0.0, -1200.0]
    );
}

#[test]
fn em_only_tools_that_cannot_be_fused_are_refused_with_the_reason() {
    let sensor = "em_device = \"em\"\nem_sensor = \"needle-coil\"\n";
    let x_off_axis = "em_calibration = { tool_from_coil = { position_mm = [0, 2, 0], orientation_wxyz = [1, 0, 0, 0] } }\n";
    let cases = [
        (
            false,
            "",
            "needs optical_device (and markers), or em_device and em_sensor",
        ),
        (
            false,
            "em_device = \"em\"\n",
            "em_device needs tools[0].em_sensor",
        ),
        (
            false,
            &format!("{sensor}markers_mm = [[0, 0, 0], [0, 50, 0], [25, 100, 0]]\n"),
            "markers_mm belongs to an optical tool",
        ),
        (
            false,
            &format!("{sensor}serial = \"3A11F00C\"\n"),
            "serial belongs to an optical tool",
        ),
        (false, &format!("{sensor}em_dof = 4\n"), "em_dof must be 5"),
        (false, "em_dof = 5\n", "em_dof needs tools[0].em_device"),
        (true, sensor, "give tools[0].em_calibration.optical_from_em"),
        (
            false,
            &format!("{sensor}em_dof = 5\n{x_off_axis}"),
            "the tool origin must lie on the coil's axis; tool_from_coil puts it 2.000 mm off",
        ),
        (
            false,
            &format!("{sensor}em_calibration = {{ file = \"cal.toml\" }}\n"),
            "an EM-only tool takes its calibration inline",
        ),
        (
            false,
            &format!("{sensor}em_only_valid_ms = 500\n"),
            "an EM-only tool's poses are valid for [engine] valid_for_ms",
        ),
    ];
    for (with_optical, tool, expected) in cases {
        let err = resolve(&em_deployment(with_optical, tool))
            .unwrap_err()
            .to_string();
        assert!(err.contains(expected), "{tool:?}: {err}");
    }
    // A 6-DoF sensor off the origin is fine: its roll is measured.
    resolve(&em_deployment(false, &format!("{sensor}{x_off_axis}"))).unwrap();
}

/// The minimal deployment with an MTi on the pointer: `device` goes into the IMU's
/// `[[devices]]` table after its kind and driver, `xsens` into `[devices.xsens]`.
fn imu_device(device: &str, xsens: &str, sim: &str) -> String {
    let tool = minimal().replace(
        "markers_mm = [[0, 0, 0], [0, 50, 0], [25, 100, 0]]\n",
        "markers_mm = [[0, 0, 0], [0, 50, 0], [25, 100, 0]]\nimu_device = \"imu\"\n",
    );
    format!(
        "[[devices]]\nname = \"imu\"\nkind = \"imu\"\ndriver = \"xsens\"\n{device}\n[devices.xsens]\nport = \"mti\"\n{xsens}\n{sim}\n{tool}"
    )
}

#[test]
fn an_imu_resolves_with_its_line_rate_checked_and_an_emulation_model() {
    let d = resolve(&imu_device(
        "rate_hz = 1000",
        "",
        "[devices.sim]\nmodel = \"mti-300\"\nclock_drift_ppm = 40",
    ))
    .unwrap();
    let imu = d.device("imu").unwrap();
    assert_eq!(imu.kind, DeviceKind::Imu);
    assert_eq!(imu.service(), "posebus/imu/samples");
    let Driver::Xsens(xsens) = &imu.driver else {
        panic!("{:?}", imu.driver)
    };
    assert_eq!(xsens.baud, defaults::XSENS_BAUD);
    assert!(xsens.port.ends_with("mti") && xsens.port.is_absolute());
    let sim = imu.sim.as_ref().unwrap();
    assert_eq!(sim.emulate, Some(EmulatedModel::Mti(MtiModel::Mti300)));
    assert_eq!(sim.imu_errors, Some(ImuErrorModel::MTI_300));
    assert_eq!(d.tools[0].imu_device.as_deref(), Some("imu"));
    assert_eq!(d.emulated_devices().count(), 1);
    // A perfect IMU for tests, at the default 400 Hz.
    let d = resolve(&imu_device(
        "",
        "orientation = true",
        "[devices.sim]\nmodel = \"mti-300\"\nerrors = \"none\"",
    ))
    .unwrap();
    let imu = d.device("imu").unwrap();
    assert_eq!(imu.rate_hz, 400.0);
    assert_eq!(
        imu.sim.as_ref().unwrap().imu_errors,
        Some(ImuErrorModel::NONE)
    );
}

#[test]
fn bad_imu_settings_are_refused_with_the_reason() {
    let cases = [
        (
            imu_device("rate_hz = 300", "", ""),
            "300 Hz is not an MTi output rate",
        ),
        (
            imu_device("rate_hz = 1000", "orientation = true", ""),
            "orientation comes at up to 400 Hz",
        ),
        (
            imu_device("rate_hz = 1000", "baud = 115200", ""),
            "1000 messages/s of 54 bytes need 600000 baud",
        ),
        (
            imu_device("", "baud = 1000000", ""),
            "not a rate an MTi and a Linux serial port share",
        ),
        (
            imu_device("", "", "[devices.sim]\nmodel = \"polaris\""),
            "does not measure what kind says",
        ),
        (
            imu_device(
                "",
                "",
                "[devices.sim]\nmodel = \"mti-300\"\nerrors = \"some\"",
            ),
            "devices[0].sim.errors \"some\" is unknown",
        ),
        (
            imu_device("", "", "").replace("driver = \"xsens\"", "driver = \"sim\""),
            "the simulator plays an IMU on its wire only",
        ),
        (
            imu_device("", "", "").replace("kind = \"imu\"", "kind = \"em\""),
            "driver = \"xsens\" reads an IMU",
        ),
        (
            imu_device("", "", "").replace("imu_device = \"imu\"", "imu_device = \"optical\""),
            "tools[0].imu_device \"optical\" is not an IMU",
        ),
        (
            format!(
                "{}[[tools]]\nname = \"probe\"\noptical_device = \"optical\"\nmarkers_mm = [[0, 0, 0], [0, 40, 0], [30, 90, 0]]\nimu_device = \"imu\"\n",
                imu_device("", "", "").replace("[scene]\n", "")
            ),
            "IMU \"imu\" is the imu_device of 2 tools",
        ),
        (
            format!(
                "[[devices]]\nname = \"em\"\nkind = \"em\"\ndriver = \"sim\"\n{}",
                imu_device("", "", "").replace(
                    "imu_device = \"imu\"\n",
                    "imu_device = \"imu\"\nem_device = \"em\"\nem_sensor = \"coil\"\n"
                )
            ),
            "has an EM coil and an IMU",
        ),
        (
            format!(
                "[engine.imu]\nvalid_error_mm = -1\n{}",
                imu_device("", "", "")
            ),
            "engine.imu.valid_error_mm",
        ),
    ];
    for (text, expected) in cases {
        let err = resolve(&text).unwrap_err().to_string();
        assert!(err.contains(expected), "{expected:?} not in {err}");
    }
}

/// What `posebus calibrate imu --out` writes for the pointer, with `change` applied.
fn imu_calibration_text(change: impl Fn(&mut imu_calibration_file::ImuCalibrationFile)) -> String {
    let mut file = imu_calibration_file::ImuCalibrationFile {
        tool: "pointer".into(),
        imu: Some("posebus/imu/samples".into()),
        tool_from_imu: imu_calibration_file::Mount {
            orientation_wxyz: [0.9962, 0.0, 0.0872, 0.0],
            position_mm: Some([10.0, 40.0, -5.0]),
        },
        imu_lag_s: 0.002,
        lag_quality: 0.98,
        gyro_bias_rad_s: [0.001, -0.002, 0.003],
        accel_bias_mm_s2: [10.0, -5.0, 2.0],
        gravity_tracker_mm_s2: [0.0, -9806.0, 0.0],
    };
    change(&mut file);
    file.to_toml()
}

fn with_imu_calibration(name: &str, contents: &str) -> std::path::PathBuf {
    let dir =
        std::env::temp_dir().join(format!("posebus-config-test-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("imu.toml"), contents).unwrap();
    let deployment = imu_device("", "", "").replace(
        "imu_device = \"imu\"\n",
        "imu_device = \"imu\"\n[tools.imu_calibration]\nfile = \"imu.toml\"\n",
    );
    let path = dir.join("deployment.toml");
    std::fs::write(&path, &deployment).unwrap();
    path
}

#[test]
fn an_imu_calibration_file_is_loaded_and_checked() {
    let path = with_imu_calibration("imu-ok", &imu_calibration_text(|_| {}));
    let d = Deployment::load(&path).unwrap();
    let cal = d.tools[0].imu_calibration.unwrap();
    assert_eq!(cal.position_mm, Some([10.0, 40.0, -5.0]));
    assert!((cal.orientation_wxyz.iter().map(|v| v * v).sum::<f64>() - 1.0).abs() < 1e-12);
    let refused = [
        (
            imu_calibration_text(|f| f.tool = "probe".into()),
            "for tool \"probe\", not \"pointer\"",
        ),
        (
            imu_calibration_text(|f| f.gravity_tracker_mm_s2 = [0.0, -5000.0, 0.0]),
            "magnitude of 5000 mm/s^2",
        ),
        (
            imu_calibration_text(|f| f.tool_from_imu.orientation_wxyz = [0.5, 0.0, 0.0, 0.0]),
            "not a unit quaternion",
        ),
        (
            imu_calibration_text(|f| f.lag_quality = 0.3),
            "lag_quality 0.300 is below 0.8",
        ),
        (
            imu_calibration_text(|f| f.imu_lag_s = f64::NAN),
            "not a finite number",
        ),
        ("tool = 3\n".to_string(), "imu.toml:1:8"),
    ];
    for (i, (text, expected)) in refused.iter().enumerate() {
        let path = with_imu_calibration(&format!("imu-bad-{i}"), text);
        let err = Deployment::load(&path).unwrap_err().to_string();
        assert!(err.contains(expected), "{expected:?} not in {err}");
        assert!(err.contains("imu.toml"), "{err}");
    }
}

#[test]
fn a_tool_names_another_tool_as_its_reference_and_a_wrong_one_is_refused() {
    let with_reference = |reference: &str| {
        minimal()
            .replace(
                "[scene]",
                "[[tools]]\nname = \"patient\"\noptical_device = \"optical\"\n\
                 markers_mm = [[0, 0, 0], [0, 60, 0], [40, 90, 0]]\n\n[scene]",
            )
        .replace(
            "markers_mm = [[0, 0, 0], [0, 50, 0], [25, 100, 0]]\n",
            &format!("markers_mm = [[0, 0, 0], [0, 50, 0], [25, 100, 0]]\nreference = \"{reference}\"\n"),
        )
    };
    let d = resolve(&with_reference("patient")).unwrap();
    assert_eq!(d.tools[0].reference.as_deref(), Some("patient"));
    assert_eq!(d.tools[1].reference, None);
    let err = resolve(&with_reference("phantom")).unwrap_err().to_string();
    assert!(
        err.contains("tools[0].reference \"phantom\" is not a tool"),
        "{err}"
    );
    let err = resolve(&with_reference("pointer")).unwrap_err().to_string();
    assert!(err.contains("cannot be its own reference"), "{err}");
}

#[test]
fn an_em_device_places_its_coils_through_the_field_generator_s_own_tool() {
    let base = Deployment::embedded_default();
    assert!(base.devices.iter().all(|d| d.generator_tool.is_none()));
    let text = posebus_config_default_with_generator(
        "tool_from_coil = { position_mm = [0, 20, -10], orientation_wxyz = [1, 0, 0, 0] }\n\
         generator_from_em = { position_mm = [0, -150, 0], orientation_wxyz = [1, 0, 0, 0] }\n",
    );
    let d = resolve(&text).unwrap();
    assert_eq!(
        d.device("em").unwrap().generator_tool.as_deref(),
        Some("generator")
    );
    let cal = d.tools[0]
        .em
        .as_ref()
        .unwrap()
        .calibration
        .as_ref()
        .unwrap();
    assert!(cal.generator_relative);
    assert_eq!(cal.optical_from_em.position_mm, [0.0, -150.0, 0.0]);
    // The fixed Y, or a file, is refused then: it is relative to the camera.
    let fixed = posebus_config_default_with_generator(
        "tool_from_coil = { position_mm = [0, 20, -10], orientation_wxyz = [1, 0, 0, 0] }\n\
         optical_from_em = { position_mm = [0, 0, -1200], orientation_wxyz = [1, 0, 0, 0] }\n",
    );
    let err = resolve(&fixed).unwrap_err().to_string();
    assert!(err.contains("generator_from_em"), "{err}");
    // The generator tool must be an optical tool of the deployment.
    let unknown = text.replace("generator_tool = \"generator\"", "generator_tool = \"fg\"");
    let err = resolve(&unknown).unwrap_err().to_string();
    assert!(err.contains("\"fg\" is not a tool"), "{err}");
}

/// The embedded default with a tool `generator` on the field generator, named by the EM
/// device, and the pointer's coil calibration replaced by `calibration`.
fn posebus_config_default_with_generator(calibration: &str) -> String {
    let mut file: toml::Table = crate::DEFAULT_DEPLOYMENT.parse().unwrap();
    for device in file["devices"].as_array_mut().unwrap() {
        let device = device.as_table_mut().unwrap();
        if device["name"].as_str() == Some("em") {
            device.insert("generator_tool".into(), "generator".into());
        }
    }
    let tools = file["tools"].as_array_mut().unwrap();
    let pointer = tools[0].as_table_mut().unwrap();
    pointer.insert(
        "em_calibration".into(),
        toml::Value::Table(calibration.parse().unwrap()),
    );
    tools.push(toml::Value::Table(
        "name = \"generator\"\noptical_device = \"optical\"\n\
         markers_mm = [[0, 0, 0], [100, 0, 0], [0, 80, 0], [70, 60, 25]]"
            .parse()
            .unwrap(),
    ));
    toml::to_string(&file).unwrap()
}

#[test]
fn a_tool_may_have_its_own_motion_model_given_whole() {
    let still = minimal().replace(
        "markers_mm = [[0, 0, 0], [0, 50, 0], [25, 100, 0]]\n",
        "markers_mm = [[0, 0, 0], [0, 50, 0], [25, 100, 0]]\nprocess_accel_mm_s2 = 5\nprocess_angular_accel_deg_s2 = 0.5\n",
    );
    let d = resolve(&still).unwrap();
    let process = d.tools[0].process.unwrap();
    assert_eq!(process.accel_mm_s2, 5.0);
    assert!((process.angular_accel_rad_s2 - 0.5f64.to_radians()).abs() < 1e-12);
    assert_eq!(resolve(&minimal()).unwrap().tools[0].process, None);
    let half = minimal().replace(
        "markers_mm = [[0, 0, 0], [0, 50, 0], [25, 100, 0]]\n",
        "markers_mm = [[0, 0, 0], [0, 50, 0], [25, 100, 0]]\nprocess_accel_mm_s2 = 5\n",
    );
    let err = resolve(&half).unwrap_err().to_string();
    assert!(err.contains("give both"), "{err}");
}

#[test]
fn a_phantom_needs_a_reference_tool_and_sane_values() {
    let with = |table: &str| {
        DEFAULT_DEPLOYMENT.replace(
            "[scene.phantom]\nreference = \"patient\"\n",
            &format!("[scene.phantom]\n{table}\n"),
        )
    };
    let cases = [
        (
            "reference = \"nobody\"",
            "scene.phantom.reference \"nobody\" is not a tool",
        ),
        (
            "reference = \"patient\"\nspacing_mm = 0.1",
            "scene.phantom.spacing_mm must be between 0.25 and 10 mm",
        ),
        (
            "reference = \"patient\"\nregistration_fle_mm = -1",
            "scene.phantom.registration_fle_mm must be between 0 and 10 mm",
        ),
        (
            "reference = \"patient\"\nvolume = \" \"",
            "scene.phantom.volume must not be empty",
        ),
    ];
    for (table, expected) in cases {
        let text = with(table);
        assert_ne!(text, DEFAULT_DEPLOYMENT, "the test edits the file");
        let err = Deployment::from_toml(&text, "t.toml")
            .unwrap_err()
            .to_string();
        assert!(err.contains(expected), "{expected:?} not in {err}");
    }
}

#[test]
fn a_probe_s_ultrasound_image_needs_a_calibrated_video_device() {
    let probe = |device_extra: &str, table: &str| {
        DEFAULT_DEPLOYMENT
            .replace("height = 576\n", &format!("height = 576\n{device_extra}"))
            .replacen(
                "marker_sigma_mm = 0.3\n\n[scene]",
                &format!("marker_sigma_mm = 0.3\n\n[tools.ultrasound]\n{table}\n\n[scene]"),
                1,
            )
    };
    let good = "device = \"us\"\nprobe_from_image = { position_mm = [-36, -5, 0], orientation_wxyz = [1, 0, 0, 0] }";
    let d = Deployment::from_toml(&probe("spacing_mm = [0.1, 0.125]\n", good), "t.toml").unwrap();
    let image = d.tools[1].ultrasound.clone().unwrap();
    assert_eq!(image.device, "us");
    assert_eq!(image.size_mm, [72.0, 72.0]);
    assert_eq!(image.probe_from_image.position_mm, [-36.0, -5.0, 0.0]);
    assert!(d.tools[0].ultrasound.is_none());
    let cases = [
        (probe("", good), "has no pixel spacing"),
        (
            probe(
                "spacing_mm = [0.1, 0.1]\n",
                &good.replace("\"us\"", "\"optical\""),
            ),
            "\"optical\" is not an ultrasound device",
        ),
        (
            probe(
                "spacing_mm = [0.1, 0.1]\n",
                &good.replace("\"us\"", "\"nope\""),
            ),
            "\"nope\" is not a device of this deployment",
        ),
    ];
    for (text, expected) in cases {
        let err = Deployment::from_toml(&text, "t.toml")
            .unwrap_err()
            .to_string();
        assert!(err.contains(expected), "{expected:?} not in {err}");
    }
}
