//! The checked-in C header must match the Rust types, in text and in layout.
//!
//! 1. cbindgen regenerates the header from this crate; it must equal
//!    `include/posebus_schema.h` (set `POSEBUS_UPDATE_HEADER=1` to rewrite it).
//! 2. A C program compiled against the header prints the size, alignment and field offsets
//!    of every type; they must equal Rust's.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;

use iceoryx2::prelude::ZeroCopySend;
use posebus_shm_schema::*;

fn crate_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Rust's view of one type: its C name, size, alignment and (field, offset) pairs.
struct Layout {
    c_name: &'static str,
    size: usize,
    align: usize,
    fields: Vec<(&'static str, usize)>,
    type_name: Option<&'static str>,
}

macro_rules! layout {
    ($ty:ident, $c:literal, [$($field:ident),* $(,)?]) => {
        Layout {
            c_name: $c,
            size: core::mem::size_of::<$ty>(),
            align: core::mem::align_of::<$ty>(),
            fields: vec![$((stringify!($field), core::mem::offset_of!($ty, $field))),*],
            // SAFETY: type_name only returns the string given to #[type_name].
            type_name: Some(unsafe { <$ty as ZeroCopySend>::type_name() }),
        }
    };
}

fn layouts() -> Vec<Layout> {
    vec![
        layout!(Name, "PosebusName", [bytes]),
        layout!(Pose, "PosebusPose", [position_mm, orientation_wxyz]),
        layout!(
            Stamp,
            "PosebusStamp",
            [seq, t_meas_ns, t_arrival_ns, t_publish_ns, device_frame]
        ),
        layout!(
            OpticalTool,
            "PosebusOpticalTool",
            [
                tracker_from_tool,
                rms_error_mm,
                markers_mm,
                name,
                port_handle,
                port_status,
                flags,
                marker_count,
                marker_visible,
                marker_out_of_volume
            ]
        ),
        layout!(
            OpticalFrame,
            "PosebusOpticalFrame",
            [
                stamp,
                tools,
                stray_markers_mm,
                device,
                tool_count,
                stray_count,
                system_status,
                reserved
            ]
        ),
        layout!(
            EmSensor,
            "PosebusEmSensor",
            [
                tracker_from_sensor,
                error_rms_mm,
                name,
                port_handle,
                port_status,
                flags,
                reserved
            ]
        ),
        layout!(
            EmFrame,
            "PosebusEmFrame",
            [stamp, sensors, device, sensor_count, system_status]
        ),
        layout!(
            ImuSample,
            "PosebusImuSample",
            [
                stamp,
                angular_velocity_rad_s,
                specific_force_mm_s2,
                delta_q_wxyz,
                delta_v_mm_s,
                orientation_wxyz,
                device_time_ns,
                device,
                status_word,
                flags
            ]
        ),
        layout!(
            ReferencePose,
            "PosebusReferencePose",
            [
                reference,
                reference_from_tool,
                covariance,
                t_meas_ns,
                valid,
                status
            ]
        ),
        layout!(
            FusedPose,
            "PosebusFusedPose",
            [
                seq,
                t_pose_ns,
                t_tick_ns,
                t_publish_ns,
                t_meas_ns,
                t_arrival_ns,
                device_frame,
                measurement_age_ns,
                valid_for_ns,
                tracker_from_tool,
                velocity_mm_s,
                angular_velocity_rad_s,
                covariance,
                em_discrepancy_mm,
                em_discrepancy_rad,
                tool,
                status,
                markers_used,
                markers_total,
                valid,
                provenance,
                reference
            ]
        ),
        layout!(LatencyHistogram, "PosebusLatencyHistogram", [counts]),
        layout!(
            InputStats,
            "PosebusInputStats",
            [
                received,
                rejected,
                lost,
                restarts,
                out_of_order,
                last_t_meas_ns,
                publishers,
                reserved,
                service
            ]
        ),
        layout!(
            ToolStats,
            "PosebusToolStats",
            [
                fused,
                markers_rejected,
                em_rejected,
                too_old,
                replays,
                resets,
                tool
            ]
        ),
        layout!(
            EngineStats,
            "PosebusEngineStats",
            [
                seq,
                t_publish_ns,
                t_start_ns,
                period_ns,
                ticks,
                skipped_periods,
                overruns,
                lateness_last_ns,
                lateness_max_ns,
                compute_last_ns,
                compute_max_ns,
                poses_published,
                lateness,
                compute,
                inputs,
                tools,
                input_count,
                tool_count,
                rt_flags,
                cpu,
                priority,
                reserved
            ]
        ),
        layout!(
            Health,
            "PosebusHealth",
            [
                seq,
                t_publish_ns,
                t_start_ns,
                published,
                rejected,
                errors,
                reconnects,
                process,
                detail,
                pid,
                state
            ]
        ),
        layout!(
            PeerClock,
            "PosebusPeerClock",
            [
                seq,
                t_publish_ns,
                t_estimate_ns,
                t_last_exchange_ns,
                offset_ns,
                offset_bound_ns,
                offset_sigma_ns,
                drift_ms_per_min,
                drift_sigma_ms_per_min,
                drift_bound_ms_per_min,
                min_round_trip_ns,
                exchanges,
                lost_exchanges,
                exchanges_used,
                flags,
                peer
            ]
        ),
        layout!(
            TruthTool,
            "PosebusTruthTool",
            [
                tracker_from_tool,
                velocity_mm_s,
                angular_velocity_rad_s,
                name,
                hidden_markers,
                reserved
            ]
        ),
        layout!(
            TruthFrame,
            "PosebusTruthFrame",
            [stamp, tools, tool_count, reserved]
        ),
        layout!(
            UsFrameHeader,
            "PosebusUsFrameHeader",
            [
                stamp,
                spacing_mm,
                dropped_total,
                device,
                width,
                height,
                stride_bytes,
                format
            ]
        ),
    ]
}

/// The header: cbindgen's output plus the iceoryx2 type names, which C and Python
/// subscribers must declare to open a service.
fn generate_header() -> String {
    let config = cbindgen::Config::from_file(crate_dir().join("cbindgen.toml"))
        .expect("cbindgen.toml parses");
    let bindings = cbindgen::Builder::new()
        .with_crate(crate_dir())
        .with_config(config)
        .generate()
        .expect("cbindgen generates the header");
    let mut out = Vec::new();
    bindings.write(&mut out);
    let header = String::from_utf8(out).expect("header is UTF-8");
    let mut header = without_associated_constants(&header);
    let guard_end = header.rfind("#endif").expect("include guard");
    let mut names = String::from(
        "/* Flag bits (the Rust modules tool_flags, em_flags, imu_flags, status, reference_status,\n   provenance, rt_flags, peer_clock_flags). */\n",
    );
    for (name, value) in flag_defines() {
        writeln!(names, "#define {name} 0x{value:X}u").unwrap();
    }
    names.push_str("\n/* iceoryx2 type names of the samples and their parts. */\n");
    for layout in layouts() {
        let define = layout.c_name.trim_start_matches("Posebus");
        let define = screaming_snake(define);
        writeln!(
            names,
            "#define POSEBUS_TYPE_NAME_{define} \"{}\"",
            layout.type_name.unwrap()
        )
        .unwrap();
    }
    names.push('\n');
    header.insert_str(guard_end, &names);
    header
}

/// Drops the macros cbindgen makes of Rust associated constants (`Stamp::ZERO` becomes
/// `#define PosebusStamp_ZERO ...`) with their comments: they are Rust-side initial values
/// and refer to each other in ways C cannot use.
fn without_associated_constants(header: &str) -> String {
    let mut kept: Vec<&str> = Vec::new();
    for line in header.lines() {
        let is_associated = line
            .strip_prefix("#define Posebus")
            .and_then(|rest| rest.split_whitespace().next())
            .is_some_and(|name| name.contains('_'));
        if is_associated {
            while kept.last().is_some_and(|l| l.starts_with("//")) {
                kept.pop();
            }
            // The blank line that separated the macro from what follows.
            continue;
        }
        kept.push(line);
    }
    let mut out = kept.join("\n");
    out.push('\n');
    while out.contains("\n\n\n") {
        out = out.replace("\n\n\n", "\n\n");
    }
    out
}

/// Lists a flag module's bits with C names; refuses a list that misses a bit of `ALL`.
macro_rules! flags {
    ($module:ident, $c_prefix:literal, [$($bit:ident),* $(,)?]) => {{
        let list = vec![$((concat!($c_prefix, stringify!($bit)), $module::$bit)),*];
        let listed = list.iter().fold(0, |all, (_, bit)| all | bit);
        assert_eq!(listed, $module::ALL, "a bit of {} is missing from the C header list", stringify!($module));
        list
    }};
}

fn flag_defines() -> Vec<(&'static str, u32)> {
    let mut all = flags!(
        tool_flags,
        "POSEBUS_TOOL_FLAG_",
        [
            TRANSFORM_VALID,
            MISSING,
            DISABLED,
            OUT_OF_VOLUME,
            PARTIALLY_OUT_OF_VOLUME
        ]
    );
    all.extend(flags!(
        em_flags,
        "POSEBUS_EM_FLAG_",
        [
            POSE_VALID,
            MISSING,
            DISABLED,
            OUT_OF_VOLUME,
            PARTIALLY_OUT_OF_VOLUME,
            FIVE_DOF
        ]
    ));
    all.extend(flags!(
        imu_flags,
        "POSEBUS_IMU_FLAG_",
        [
            RATE_VALID,
            ACCELERATION_VALID,
            DELTA_VALID,
            ORIENTATION_VALID,
            CLIPPED,
            HIGH_RATE
        ]
    ));
    all.extend(flags!(
        status,
        "POSEBUS_STATUS_",
        [
            FULL_OPTICAL,
            PARTIAL_OPTICAL,
            EM_AIDED,
            IMU_AIDED,
            PREDICTED_ONLY,
            NOT_INITIALIZED,
            STALE,
            OUTLIER_REJECTED,
            FILTER_RESET,
            OPTICAL_LOST,
            EM_LOST,
            EM_ONLY,
            FIVE_DOF,
            UNCERTAIN
        ]
    ));
    all.extend(flags!(
        reference_status,
        "POSEBUS_REFERENCE_STATUS_",
        [NO_REFERENCE, TOOL_INVALID, REFERENCE_INVALID]
    ));
    all.extend(flags!(
        provenance,
        "POSEBUS_PROVENANCE_",
        [LIVE, EMULATED, SIMULATED, REPLAY]
    ));
    all.extend(flags!(
        peer_clock_flags,
        "POSEBUS_PEER_CLOCK_FLAG_",
        [SYNCHRONIZED, DRIFT_ESTIMATED, PEER_LOST]
    ));
    all.extend(flags!(
        rt_flags,
        "POSEBUS_RT_FLAG_",
        [PINNED, FIFO, MEMORY_LOCKED, INPUT_DRIVEN]
    ));
    // Values, not bits.
    all.extend([
        ("POSEBUS_PIXEL_FORMAT_GRAY8", pixel_format::GRAY8),
        ("POSEBUS_PIXEL_FORMAT_BGR8", pixel_format::BGR8),
    ]);
    all
}

fn screaming_snake(camel: &str) -> String {
    let mut out = String::new();
    for (i, c) in camel.chars().enumerate() {
        if c.is_uppercase() && i > 0 {
            out.push('_');
        }
        out.push(c.to_ascii_uppercase());
    }
    out
}

fn header_path() -> PathBuf {
    crate_dir().join("include").join("posebus_schema.h")
}

#[test]
fn checked_in_header_matches_the_rust_types() {
    let generated = generate_header();
    let path = header_path();
    if std::env::var_os("POSEBUS_UPDATE_HEADER").is_some() {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, &generated).unwrap();
    }
    let checked_in = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        checked_in == generated,
        "{} is out of date with the Rust schema: run POSEBUS_UPDATE_HEADER=1 cargo test -p posebus-shm-schema --test c_header and commit the header",
        path.display()
    );
}

#[test]
fn c_compiler_sees_the_same_layout_as_rust() {
    let layouts = layouts();
    let mut program = String::from(
        "#include <stdio.h>\n#include <stddef.h>\n#include \"posebus_schema.h\"\nint main(void) {\n",
    );
    let mut expected = String::new();
    for l in &layouts {
        writeln!(
            program,
            "  printf(\"{0} size %zu align %zu\\n\", sizeof({0}), _Alignof({0}));",
            l.c_name
        )
        .unwrap();
        writeln!(expected, "{} size {} align {}", l.c_name, l.size, l.align).unwrap();
        for (field, offset) in &l.fields {
            writeln!(
                program,
                "  printf(\"{0}.{1} %zu\\n\", offsetof({0}, {1}));",
                l.c_name, field
            )
            .unwrap();
            writeln!(expected, "{}.{} {}", l.c_name, field, offset).unwrap();
        }
    }
    program.push_str("  return 0;\n}\n");

    let dir = std::env::temp_dir().join(format!("posebus-c-layout-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let source = dir.join("layout.c");
    let binary = dir.join("layout");
    std::fs::write(&source, program).unwrap();
    // Compile against the freshly generated header (the other test compares it with the
    // checked-in one), so the two tests never race on the file.
    std::fs::write(dir.join("posebus_schema.h"), generate_header()).unwrap();
    compile(&source, &binary, &dir);
    let output = Command::new(&binary).output().expect("layout program runs");
    assert!(output.status.success());
    let printed = String::from_utf8(output.stdout).unwrap();
    std::fs::remove_dir_all(&dir).ok();
    assert_eq!(printed, expected, "C and Rust disagree on a layout");
}

fn compile(source: &Path, binary: &Path, include_dir: &Path) {
    let compiler = std::env::var("CC").unwrap_or_else(|_| "cc".to_string());
    let status = Command::new(&compiler)
        .arg("-std=c11")
        .arg("-Wall")
        .arg("-Werror")
        .arg("-I")
        .arg(include_dir)
        .arg(source)
        .arg("-o")
        .arg(binary)
        .status()
        .unwrap_or_else(|e| panic!("cannot run the C compiler {compiler:?}: {e}"));
    assert!(status.success(), "the header does not compile as C11");
}
