//! `posebus igtl` with real TCP clients: TRANSFORM messages equal to the fused poses,
//! IMAGE messages of the ultrasound stream, protocol v3 for a client that speaks it, a
//! garbage client closed while the others are served, STATUS when the pose turns invalid.

use std::io::{Read as _, Write as _};
use std::net::TcpStream;
use std::time::{Duration, Instant};

use posebus_igtl::{Body, Decoder, DeviceName, Message, Timestamp, V3};
use posebus_shm_schema::FusedPose;
use posebus_tests::{Namespace, ReferenceLoop, Watchdog, free_port, wait_until};
use posebus_transport::Subscriber;

fn connect(port: u16) -> TcpStream {
    let mut stream = None;
    assert!(
        wait_until(Duration::from_secs(20), || {
            stream = TcpStream::connect(("127.0.0.1", port)).ok();
            stream.is_some()
        }),
        "the server does not accept"
    );
    let stream = stream.unwrap();
    stream
        .set_read_timeout(Some(Duration::from_millis(200)))
        .unwrap();
    stream
}

/// Reads messages for `duration`, calling `meanwhile` between reads.
fn read_for(
    stream: &mut TcpStream,
    decoder: &mut Decoder,
    duration: Duration,
    mut meanwhile: impl FnMut(),
) -> Vec<Message> {
    let mut messages = Vec::new();
    let mut buffer = vec![0u8; 1 << 16];
    let end = Instant::now() + duration;
    while Instant::now() < end {
        meanwhile();
        match stream.read(&mut buffer) {
            Ok(0) => break,
            Ok(n) => {
                let mut rest = &buffer[..n];
                while !rest.is_empty() {
                    let taken = decoder.push(rest);
                    rest = &rest[taken..];
                    while let Some(m) = decoder.next_message() {
                        messages.push(m.expect("the server sends valid OpenIGTLink"));
                    }
                    assert!(taken > 0 || rest.is_empty(), "decoder stuck");
                }
            }
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(e) => panic!("{e}"),
        }
    }
    messages
}

fn named<'a>(messages: &'a [Message], name: &str) -> impl Iterator<Item = &'a Message> {
    let name = name.to_string();
    messages
        .iter()
        .filter(move |m| m.device_name.as_str() == name)
}

#[test]
fn clients_receive_the_fused_poses_and_images_and_a_garbage_client_is_closed() {
    let _watchdog = Watchdog::start("igtl", Duration::from_secs(120));
    let ns = Namespace::new("igtl");
    let config = ns.file("direct.toml", &posebus_tests::direct_default_deployment());
    let config = config.to_str().unwrap();
    let node = ns.node("test");
    let mut fused = Subscriber::<FusedPose>::open(&node, "posebus/fused/pointer", 512).unwrap();
    let _sim = ns.spawn("posebus-sim", &["--config", config]);
    let mut fusion = ns.spawn("posebus-fusion", &["--config", config]);
    let _us = ns.spawn("posebus-us", &["--config", config]);
    let port = free_port().to_string();
    let mut server = ns.spawn(
        "posebus",
        &["igtl", "--config", config, "--port", &port, "--summary"],
    );
    let port: u16 = port.parse().unwrap();

    // A plain client (header version 1) and one that speaks protocol v3.
    let mut plain = connect(port);
    let mut v3 = connect(port);
    let hello = Message {
        v3: Some(V3::default()),
        ..Message::new(
            DeviceName::new("Client").unwrap(),
            Timestamp(0),
            Body::empty(posebus_igtl::Name::new("GET_STATUS").unwrap()),
        )
    };
    v3.write_all(&hello.to_bytes().unwrap()).unwrap();
    // A client that sends garbage.
    let mut garbage = connect(port);
    garbage
        .write_all(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n")
        .unwrap();

    let (mut plain_decoder, mut v3_decoder) = (Decoder::new(1 << 24), Decoder::new(1 << 24));
    let _ = read_for(&mut v3, &mut v3_decoder, Duration::from_millis(500), || {});
    // Every fused pose of the window, to compare the transforms with.
    let mut history: Vec<FusedPose> = Vec::new();
    while let Some(p) = fused.receive().unwrap() {
        history.push(*p);
    }
    // The server is an ordinary process with a 60 Hz loop: a bare loop of that kind beside
    // it shows what this machine allows one in the same window.
    let reference = ReferenceLoop::ordinary(60.0);
    let plain_messages = read_for(
        &mut plain,
        &mut plain_decoder,
        Duration::from_secs(3),
        || {
            while let Some(p) = fused.receive().unwrap() {
                history.push(*p);
            }
        },
    );
    let share = reference.finish();
    while let Some(p) = fused.receive().unwrap() {
        history.push(*p);
    }
    let v3_messages = read_for(&mut v3, &mut v3_decoder, Duration::from_millis(500), || {});

    // Poses at the configured 60 Hz (less the periods a loop of the server's kind could not
    // run here: a stall also turns a pose stale for a moment, and then none is sent), each
    // one of the engine's fused poses exactly (f32).
    let transforms: Vec<_> = named(&plain_messages, "pointerToTracker")
        .filter_map(|m| match &m.body {
            Body::Transform(t) => Some(t.to_row_major()),
            _ => None,
        })
        .collect();
    assert!(
        transforms.len() as f64 >= 0.7 * share * 180.0 && transforms.len() > 30,
        "{} transforms in 3 s; a 60 Hz loop ran {:.0} % of its periods",
        transforms.len(),
        100.0 * share
    );
    eprintln!(
        "igtl: {} transforms in 3 s; a 60 Hz loop ran {:.1} % of its periods",
        transforms.len(),
        100.0 * share
    );
    // The first ones may predate the test's history (queued before it subscribed).
    let checked = &transforms[30..];
    let matched = checked
        .iter()
        .filter(|t| {
            history.iter().any(|p| {
                let q = p.tracker_from_tool.position_mm;
                (t[3] - q[0]).abs() < 0.01
                    && (t[7] - q[1]).abs() < 0.01
                    && (t[11] - q[2]).abs() < 0.01
            })
        })
        .count();
    assert!(
        matched == checked.len(),
        "{matched} of {} transforms equal a fused pose",
        checked.len()
    );
    // The ultrasound frames, 720 x 576 gray.
    let images: Vec<_> = named(&plain_messages, "Image")
        .filter_map(|m| match &m.body {
            Body::Image(image) => Some(image.header.size),
            _ => None,
        })
        .collect();
    // The newest of the 25 Hz frames at each tick.
    assert!(
        images.len() as f64 >= 0.7 * share * 75.0 && !images.is_empty(),
        "{} images in 3 s; a 60 Hz loop ran {:.0} % of its periods",
        images.len(),
        100.0 * share
    );
    assert!(images.iter().all(|s| *s == [720, 576, 1]));
    assert!(plain_messages.iter().all(|m| m.v3.is_none()));
    // Protocol v3 to the client that spoke it, with the transform's status.
    let v3_transform = named(&v3_messages, "pointerToTracker")
        .find(|m| matches!(m.body, Body::Transform(_)))
        .expect("v3 transforms");
    let meta = v3_transform.v3.as_ref().expect("a v3 message");
    assert_eq!(
        meta.get("TransformStatus").and_then(|e| e.value_str()),
        Some("OK")
    );
    // The garbage client was closed: what was sent before reads out, then the end.
    let mut buffer = vec![0u8; 1 << 16];
    let end = Instant::now() + Duration::from_secs(10);
    let closed = loop {
        match garbage.read(&mut buffer) {
            Ok(0) => break true,
            Ok(_) => {}
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(_) => break true,
        }
        if Instant::now() > end {
            break false;
        }
    };
    assert!(closed, "the garbage client is still served");

    // The engine stops: the pose turns invalid, a STATUS says so, transforms stop.
    assert!(fusion.terminate().success());
    let after = read_for(
        &mut plain,
        &mut plain_decoder,
        Duration::from_secs(2),
        || {},
    );
    // (A stalled host can also turn a pose stale for a moment, and valid again: the last
    // STATUS is the one that counts.)
    let pointer: Vec<_> = named(&after, "pointerToTracker").collect();
    let last_status = pointer
        .iter()
        .rposition(|m| matches!(m.body, Body::Status(_)))
        .expect("a STATUS when the pose turns invalid");
    assert!(
        matches!(&pointer[last_status].body, Body::Status(s) if s.code.0 != 1),
        "the last STATUS says OK"
    );
    assert!(
        pointer[last_status + 1..]
            .iter()
            .all(|m| !matches!(m.body, Body::Transform(_))),
        "transforms after the pose turned invalid"
    );

    // A client that speaks v3 goes on receiving the last pose, marked INVALID.
    let mut late_v3 = connect(port);
    late_v3.write_all(&hello.to_bytes().unwrap()).unwrap();
    let v3_after = read_for(
        &mut late_v3,
        &mut Decoder::new(1 << 24),
        Duration::from_secs(2),
        || {},
    );
    let statuses: Vec<&str> = named(&v3_after, "pointerToTracker")
        .filter(|m| matches!(m.body, Body::Transform(_)))
        .filter_map(|m| m.v3.as_ref()?.get("TransformStatus")?.value_str())
        .collect();
    assert_eq!(
        statuses.last(),
        Some(&"INVALID"),
        "v3 transforms after the pose turned invalid: {statuses:?}"
    );

    assert!(server.terminate().success(), "{}", server.stderr());
    let summary: serde_json::Value = serde_json::from_str(server.stdout().trim()).unwrap();
    eprintln!("igtl server: {summary}");
    assert!(
        summary["invalid_transforms"].as_u64() > Some(0),
        "{summary}"
    );
    assert_eq!(summary["clients_accepted"], 4, "{summary}");
    assert_eq!(summary["clients_closed_for_garbage"], 1, "{summary}");
}

#[test]
fn connect_disconnect_storms_and_a_client_that_never_reads_leave_the_others_served() {
    let _watchdog = Watchdog::start("igtl storm", Duration::from_secs(120));
    let ns = Namespace::new("igtl_storm");
    let config = ns.file("direct.toml", &posebus_tests::direct_default_deployment());
    let config = config.to_str().unwrap();
    let _sim = ns.spawn("posebus-sim", &["--config", config]);
    let _fusion = ns.spawn("posebus-fusion", &["--config", config]);
    let _us = ns.spawn("posebus-us", &["--config", config]);
    let port = free_port();
    let mut server = ns.spawn(
        "posebus",
        &[
            "igtl",
            "--config",
            config,
            "--port",
            &port.to_string(),
            "--summary",
        ],
    );
    let mut good = connect(port);
    let mut decoder = Decoder::new(1 << 24);
    // Wait until poses flow.
    assert!(
        wait_until(Duration::from_secs(20), || {
            read_for(&mut good, &mut decoder, Duration::from_millis(100), || {})
                .iter()
                .any(|m| matches!(m.body, Body::Transform(_)))
        }),
        "no transforms"
    );
    // One client that never reads (it is sent images it never takes).
    let _sleeper = connect(port);
    // Hundreds of clients come and go, some after a few bytes of garbage.
    let storm = std::thread::spawn(move || {
        for i in 0..300 {
            if let Ok(mut c) = TcpStream::connect(("127.0.0.1", port)) {
                if i % 3 == 0 {
                    let _ = c.write_all(&[0xFF; 7]);
                }
                drop(c);
            }
        }
    });
    let reference = ReferenceLoop::ordinary(60.0);
    let messages = read_for(&mut good, &mut decoder, Duration::from_secs(4), || {});
    let share = reference.finish();
    storm.join().unwrap();
    let transforms = messages
        .iter()
        .filter(|m| matches!(m.body, Body::Transform(_)))
        .count();
    eprintln!(
        "igtl storm: {transforms} transforms in 4 s; a 60 Hz loop ran {:.1} % of its periods",
        100.0 * share
    );
    // 60 Hz for 4 s, less the periods a loop of the server's kind could not run here.
    assert!(
        transforms as f64 >= 0.7 * share * 240.0 && transforms > 0,
        "{transforms} transforms in 4 s during the storm; a 60 Hz loop ran {:.0} % of its periods",
        100.0 * share
    );
    assert!(server.terminate().success(), "{}", server.stderr());
    let summary: serde_json::Value = serde_json::from_str(server.stdout().trim()).unwrap();
    // Every connection of the storm was served, or refused beyond --max-clients (16).
    assert!(
        summary["clients_accepted"].as_u64().unwrap()
            + summary["clients_refused"].as_u64().unwrap()
            >= 250,
        "{summary}"
    );
    assert!(
        summary["clients_closed_for_slowness"].as_u64().unwrap() >= 1,
        "the client that never reads was not closed: {summary}"
    );
}
