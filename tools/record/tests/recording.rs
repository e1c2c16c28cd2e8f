//! Recordings written and read in-process: the `mcap` crate's own reader reads them with the
//! Foxglove schemas present; damaged files (truncated, a corrupt chunk) are read as far as
//! they can be and the damage is reported; a file of a newer schema version is refused; an
//! offline fusion of a recording is bit-identical run after run and does not depend on how
//! the inputs' frames interleave.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use posebus_config::{Deployment, DeviceKind};
use posebus_record::reader::Problem;
use posebus_record::{
    ChannelKind, Compression, ReadError, RecordingWriter, Sample, Strictness, WriterOptions, scan,
};
use posebus_scene::Scene;
use posebus_scene::frames::{em_sensor, optical_tool};
use posebus_shm_schema::{
    EmFrame, FusedPose, Health, HealthState, Name, OpticalFrame, Stamp, UsFrameHeader,
    pixel_format, status,
};

fn stamp(t: u64, seq: u64) -> Stamp {
    Stamp {
        seq,
        t_meas_ns: t,
        t_arrival_ns: t + 2_000_000,
        t_publish_ns: t + 2_100_000,
        device_frame: seq,
        provenance: posebus_shm_schema::provenance::SIMULATED,
        reserved: 0,
    }
}

/// A simulated session of the default deployment: optical at 60 Hz, EM at 40 Hz, ultrasound
/// at 25 Hz, health once a second, fused poses at 1 kHz (placeholders), `seconds` long.
/// Returns the samples in receive order as (service, log time, sample).
fn session(seconds: f64) -> Vec<(String, u64, Sample)> {
    let deployment = Deployment::embedded_default();
    let mut scene = Scene::new(&deployment).unwrap();
    let names: Vec<Name> = (scene.tools.iter())
        .map(|t| Name::new(&t.name).unwrap())
        .collect();
    let optical = scene
        .devices
        .iter()
        .position(|d| d.kind == DeviceKind::Optical)
        .unwrap();
    let em = scene
        .devices
        .iter()
        .position(|d| d.kind == DeviceKind::Em)
        .unwrap();
    let t0 = 10_000_000_000u64;
    let mut out = Vec::new();
    let steps = (seconds * 1000.0) as u64;
    let (mut n_opt, mut n_em, mut n_us) = (0, 0, 0);
    for step in 0..steps {
        let t = t0 + step * 1_000_000;
        let t_s = step as f64 * 1e-3;
        if step % 17 == 0 {
            let mut frame = OpticalFrame::EMPTY;
            frame.stamp = stamp(t, n_opt);
            frame.device = Name::new("optical").unwrap();
            scene.measure_optical(optical, t_s, |m| {
                // Every tool the camera sees: the pointer and the patient reference.
                frame.tools[frame.tool_count as usize] = optical_tool(names[m.tool], &m);
                frame.tool_count += 1;
            });
            n_opt += 1;
            out.push((
                "posebus/optical/frames".to_string(),
                t + 3_000_000,
                Sample::Optical(Box::new(frame)),
            ));
        }
        if step % 25 == 3 {
            let mut frame = EmFrame::EMPTY;
            // EM arrives later than optical: its frames interleave differently by log time.
            frame.stamp = stamp(t, n_em);
            frame.stamp.t_arrival_ns = t + 9_000_000;
            frame.stamp.t_publish_ns = t + 9_100_000;
            frame.device = Name::new("em").unwrap();
            scene.measure_em(em, t_s, |c| {
                frame.sensors[0] = em_sensor(Name::new("pointer-coil").unwrap(), &c);
                frame.sensor_count = 1;
            });
            n_em += 1;
            out.push((
                "posebus/em/frames".to_string(),
                t + 10_000_000,
                Sample::Em(Box::new(frame)),
            ));
        }
        if step % 40 == 5 {
            let mut header = UsFrameHeader::EMPTY;
            header.stamp = stamp(t, n_us);
            header.device = Name::new("us").unwrap();
            header.width = 64;
            header.height = 48;
            header.stride_bytes = 64;
            header.format = pixel_format::GRAY8;
            let pixels: Vec<u8> = (0..64 * 48).map(|i| (i as u64 + step) as u8).collect();
            n_us += 1;
            out.push((
                "posebus/us/frames".to_string(),
                t + 4_000_000,
                Sample::Us(Box::new(header), pixels),
            ));
        }
        if step % 1000 == 0 {
            let mut health = Health::EMPTY;
            health.process = Name::new("sim").unwrap();
            health.set_state(HealthState::Streaming);
            health.set_detail("simulating");
            health.seq = step / 1000;
            health.t_publish_ns = t;
            out.push((
                "posebus/health/sim".to_string(),
                t + 100_000,
                Sample::Health(Box::new(health)),
            ));
        }
        let mut pose = FusedPose::EMPTY;
        pose.tool = Name::new("pointer").unwrap();
        pose.seq = step;
        pose.t_tick_ns = t;
        pose.t_publish_ns = t + 50_000;
        pose.status = status::PREDICTED_ONLY;
        out.push((
            "posebus/fused/pointer".to_string(),
            t + 60_000,
            Sample::Fused(Box::new(pose)),
        ));
    }
    out.sort_by_key(|(_, t, _)| *t);
    out
}

fn write(path: &Path, samples: &[(String, u64, Sample)], options: WriterOptions) {
    let mut writer = RecordingWriter::create(path, options).unwrap();
    let mut ids = BTreeMap::new();
    for (service, log_time, sample) in samples {
        let id = *ids
            .entry(service.clone())
            .or_insert_with(|| writer.add_channel(service, sample.kind()).unwrap());
        writer.write(id, *log_time, sample).unwrap();
    }
    writer.close().unwrap();
}

fn temp(name: &str) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(name);
    (dir, path)
}

fn small_chunks() -> WriterOptions {
    WriterOptions {
        chunk_size: 64 << 10,
        ..WriterOptions::default()
    }
}

/// Every raw message read back, decoded: (topic, log time, sample).
fn read_back(path: &Path) -> (Vec<(String, u64, Sample)>, posebus_record::ScanReport) {
    let mut out = Vec::new();
    let report = scan(path, Strictness::Strict, |m| {
        if let Some(kind) = m.channel.kind {
            out.push((
                m.channel.topic.clone(),
                m.log_time,
                Sample::from_raw(kind, m.data).unwrap(),
            ));
        }
        true
    })
    .unwrap();
    (out, report)
}

#[test]
fn a_recording_reads_back_exactly_with_posebus_and_with_the_mcap_crate() {
    let samples = session(2.0);
    let (_dir, path) = temp("session.mcap");
    write(&path, &samples, small_chunks());

    let (back, report) = read_back(&path);
    assert_eq!(
        back, samples,
        "the raw channels give back every sample, bit for bit"
    );
    assert!(report.finalized);
    assert!(report.problems.is_empty(), "{:?}", report.problems);
    assert!(report.chunks_read > 1, "several chunks");
    assert_eq!(report.chunk_indexes, report.chunks_read);

    // The mcap crate's own reader: summary, chunk indexes, schemas and every message.
    let bytes = std::fs::read(&path).unwrap();
    let summary = mcap::read::Summary::read(&bytes)
        .unwrap()
        .expect("a summary section");
    assert!(!summary.chunk_indexes.is_empty());
    let stats = summary.stats.as_ref().expect("statistics");
    assert_eq!(stats.message_count, report.messages);
    let mut topics: BTreeMap<String, (String, String, u64)> = BTreeMap::new();
    for message in mcap::MessageStream::new(&bytes).unwrap() {
        let message = message.unwrap();
        let schema = message
            .channel
            .schema
            .as_ref()
            .expect("every channel has a schema");
        let entry = topics.entry(message.channel.topic.clone()).or_insert((
            schema.name.clone(),
            schema.encoding.clone(),
            0,
        ));
        entry.2 += 1;
        if message.channel.message_encoding == "json" {
            let value: serde_json::Value = serde_json::from_slice(&message.data).unwrap();
            assert!(value["timestamp"]["sec"].is_u64());
        }
    }
    let schema_of = |topic: &str| topics.get(topic).map(|(s, e, _)| (s.as_str(), e.as_str()));
    assert_eq!(
        schema_of("posebus/fused/pointer"),
        Some(("posebus.FusedPose.v4", "posebus.layout.v1+json"))
    );
    assert_eq!(
        schema_of("posebus/optical/frames/tf"),
        Some(("foxglove.FrameTransform", "jsonschema"))
    );
    assert_eq!(
        schema_of("posebus/em/frames/tf"),
        Some(("foxglove.FrameTransform", "jsonschema"))
    );
    assert_eq!(
        schema_of("posebus/us/frames/image"),
        Some(("foxglove.RawImage", "jsonschema"))
    );
    assert_eq!(
        schema_of("posebus/health/sim/log"),
        Some(("foxglove.Log", "jsonschema"))
    );
    assert_eq!(
        schema_of("posebus/fused/pointer/pose"),
        Some(("foxglove.PoseInFrame", "jsonschema"))
    );
    assert_eq!(
        schema_of("posebus/fused/pointer/tf"),
        Some(("foxglove.FrameTransform", "jsonschema"))
    );
    let count = |topic: &str| samples.iter().filter(|(s, _, _)| s == topic).count() as u64;
    assert_eq!(
        topics["posebus/us/frames/image"].2,
        count("posebus/us/frames")
    );
    assert_eq!(
        topics["posebus/optical/frames"].2,
        count("posebus/optical/frames")
    );
}

#[test]
fn every_compression_reads_back() {
    let samples = session(0.5);
    for compression in [Compression::None, Compression::Lz4, Compression::Zstd] {
        let (_dir, path) = temp("c.mcap");
        write(
            &path,
            &samples,
            WriterOptions {
                compression,
                ..small_chunks()
            },
        );
        assert_eq!(read_back(&path).0, samples, "{compression:?}");
    }
}

#[test]
fn a_truncated_file_is_read_up_to_its_last_complete_chunk() {
    let samples = session(2.0);
    let (_dir, path) = temp("full.mcap");
    write(&path, &samples, small_chunks());
    let bytes = std::fs::read(&path).unwrap();
    let (_, full) = read_back(&path);
    // Cut in the middle of the data: a chunk is incomplete, summary and footer are gone.
    for cut in [bytes.len() / 3, bytes.len() / 2 + 7, bytes.len() - 20] {
        let (_d, cut_path) = temp("cut.mcap");
        std::fs::write(&cut_path, &bytes[..cut]).unwrap();
        let (back, report) = read_back(&cut_path);
        assert!(!report.finalized);
        assert!(
            report
                .problems
                .iter()
                .any(|p| matches!(p, Problem::Truncated { .. })),
            "{:?}",
            report.problems
        );
        assert!(!back.is_empty());
        assert!(back.len() <= samples.len());
        assert_eq!(
            back[..],
            samples[..back.len()],
            "what is read is what was written"
        );
        if cut > bytes.len() - 100 {
            // Only the summary was cut: every message is there.
            assert_eq!(back.len(), samples.len());
            assert_eq!(report.chunks_read, full.chunks_read);
        }
        let text = posebus_record::inspect::inspect(&cut_path)
            .unwrap()
            .render();
        assert!(text.contains("NOT FINALIZED"), "{text}");
        assert!(text.contains("MISSING"), "{text}");
    }
    // The mcap crate's own reader refuses the truncated file: the recovery is ours.
    assert!(mcap::read::Summary::read(&bytes[..bytes.len() / 2]).is_err());
}

#[test]
fn a_chunk_the_recorder_never_finished_is_reported_as_such() {
    // A killed recorder leaves a chunk whose length was never filled in (all ones).
    let samples = session(1.0);
    let (_dir, path) = temp("a.mcap");
    write(&path, &samples, small_chunks());
    let mut bytes = std::fs::read(&path).unwrap();
    let (_, report) = read_back(&path);
    assert!(report.chunks_read >= 3);
    // Find the third chunk record by walking the records, and fake an unfinished one there.
    let mut offset = 8;
    let mut chunks = 0;
    while chunks < 2 {
        let opcode = bytes[offset];
        let len = u64::from_le_bytes(bytes[offset + 1..offset + 9].try_into().unwrap()) as usize;
        if opcode == 0x06 {
            chunks += 1;
        }
        offset += 9 + len;
    }
    while bytes[offset] != 0x06 {
        let len = u64::from_le_bytes(bytes[offset + 1..offset + 9].try_into().unwrap()) as usize;
        offset += 9 + len;
    }
    bytes[offset + 1..offset + 9].copy_from_slice(&u64::MAX.to_le_bytes());
    bytes.truncate(offset + 5000);
    std::fs::write(&path, &bytes).unwrap();
    let (back, report) = read_back(&path);
    assert_eq!(report.chunks_read, 2);
    assert!(!back.is_empty());
    match &report.problems[..] {
        [
            Problem::Truncated {
                offset: at, reason, ..
            },
        ] => {
            assert_eq!(*at as usize, offset);
            assert!(reason.contains("still being written"), "{reason}");
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn a_corrupt_chunk_is_skipped_and_reported() {
    for compression in [Compression::None, Compression::Zstd, Compression::Lz4] {
        a_corrupt_chunk_is_skipped_and_reported_with(compression);
    }
}

fn a_corrupt_chunk_is_skipped_and_reported_with(compression: Compression) {
    let samples = session(2.0);
    let (_dir, path) = temp("corrupt.mcap");
    write(
        &path,
        &samples,
        WriterOptions {
            compression,
            ..small_chunks()
        },
    );
    let (_, intact) = read_back(&path);
    let mut bytes = std::fs::read(&path).unwrap();
    // Flip bytes in the middle of the middle chunk's records (they end the chunk record),
    // so it fails to decompress or its CRC fails.
    let summary = mcap::read::Summary::read(&bytes).unwrap().unwrap();
    let chunk = &summary.chunk_indexes[summary.chunk_indexes.len() / 2];
    let records_end = (chunk.chunk_start_offset + chunk.chunk_length) as usize;
    let middle = records_end - chunk.compressed_size as usize / 2;
    for b in &mut bytes[middle..middle + 16] {
        *b ^= 0x5a;
    }
    std::fs::write(&path, &bytes).unwrap();
    let (back, report) = read_back(&path);
    let corrupt: Vec<_> = report
        .problems
        .iter()
        .filter(|p| matches!(p, Problem::CorruptChunk { .. }))
        .collect();
    assert_eq!(corrupt.len(), 1, "{compression:?}: {:?}", report.problems);
    assert_eq!(
        report.chunks_read,
        intact.chunks_read - 1,
        "{compression:?}: only that chunk is lost"
    );
    assert!(back.len() < samples.len() && back.len() > samples.len() / 2);
    // Everything read is exactly what was written (a subsequence of the samples).
    let mut rest = samples.iter();
    for sample in &back {
        assert!(rest.any(|s| s == sample));
    }
    let text = posebus_record::inspect::inspect(&path).unwrap().render();
    assert!(text.contains("corrupt chunk"), "{text}");
    assert!(text.contains("could not be read"), "{text}");
}

#[test]
fn a_file_of_a_newer_schema_version_is_refused() {
    let (_dir, path) = temp("v5.mcap");
    {
        let file = std::fs::File::create(&path).unwrap();
        let mut writer = mcap::Writer::new(std::io::BufWriter::new(file)).unwrap();
        let schema = writer
            .add_schema("posebus.FusedPose.v5", "posebus.layout.v1+json", b"{}")
            .unwrap();
        let channel = writer
            .add_channel(
                schema,
                "posebus/fused/pointer",
                "posebus.repr-c",
                &BTreeMap::new(),
            )
            .unwrap();
        writer
            .write_to_known_channel(
                &mcap::records::MessageHeader {
                    channel_id: channel,
                    sequence: 0,
                    log_time: 1,
                    publish_time: 1,
                },
                &[0; 64],
            )
            .unwrap();
        writer.finish().unwrap();
    }
    let mut delivered = 0;
    let error = scan(&path, Strictness::Strict, |_| {
        delivered += 1;
        true
    })
    .unwrap_err();
    assert_eq!(delivered, 0, "nothing of the file is used");
    assert!(matches!(error, ReadError::SchemaVersion { version: 5, .. }));
    let text = error.to_string();
    assert!(
        text.contains("posebus.FusedPose.v5") && text.contains("newer"),
        "{text}"
    );
    // Inspection still shows the file, and says it is refused.
    let inspection = posebus_record::inspect::inspect(&path).unwrap().render();
    assert!(inspection.contains("version 4"), "{inspection}");
    assert!(inspection.contains("refuse"), "{inspection}");
}

#[test]
fn kinds_are_known_by_their_type_names() {
    for kind in ChannelKind::ALL {
        assert_eq!(ChannelKind::from_type_name(kind.type_name()), Some(kind));
    }
    assert_eq!(ChannelKind::from_type_name("posebus.FusedPose.v1"), None);
}

/// The pointer's poses the offline fusion makes of a recording, in order.
fn fuse(path: &Path) -> Vec<FusedPose> {
    let mut poses = Vec::new();
    posebus_record::offline::fuse_recording(path, &Deployment::embedded_default(), |_, p| {
        if p.tool.as_str() == Some("pointer") {
            poses.push(*p);
        }
    })
    .unwrap();
    poses
}

fn bytes_of(poses: &[FusedPose]) -> Vec<u8> {
    use posebus_record::layout::RawSample as _;
    poses.iter().flat_map(|p| p.as_bytes().to_vec()).collect()
}

#[test]
fn the_offline_fusion_is_bit_identical_and_independent_of_the_interleaving() {
    let samples = session(3.0);
    let (_dir, path) = temp("fuse.mcap");
    write(&path, &samples, small_chunks());
    let first = fuse(&path);
    let second = fuse(&path);
    assert!(first.len() > 2500, "{} poses", first.len());
    assert_eq!(bytes_of(&first), bytes_of(&second));
    let valid = first.iter().filter(|p| p.valid == 1).count();
    assert!(valid > first.len() / 2, "{valid} of {} valid", first.len());
    for pair in first.windows(2) {
        assert_eq!(pair[1].t_tick_ns, pair[0].t_tick_ns + 1_000_000);
        assert_eq!(pair[1].seq, pair[0].seq + 1);
    }

    // The same frames with EM delivered much later (another interleaving of the inputs,
    // as a busy live process would see them): the same poses, bit for bit.
    let mut delayed = samples.clone();
    for (service, log_time, _) in &mut delayed {
        if service == "posebus/em/frames" {
            *log_time += 150_000_000;
        }
    }
    delayed.sort_by_key(|(_, t, _)| *t);
    let (_dir2, path2) = temp("delayed.mcap");
    write(&path2, &delayed, small_chunks());
    assert_eq!(bytes_of(&fuse(&path2)), bytes_of(&first));

    // And the output files of two runs are byte-identical.
    let (_dir3, out) = temp("out");
    let a = out.with_extension("a.mcap");
    let b = out.with_extension("b.mcap");
    let deployment = Deployment::embedded_default();
    posebus_record::offline::fuse_offline(&path, &deployment, &a, WriterOptions::default())
        .unwrap();
    posebus_record::offline::fuse_offline(&path, &deployment, &b, WriterOptions::default())
        .unwrap();
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    let (poses, _) = read_back(&a);
    let pointer: Vec<_> = (poses.iter())
        .filter(|(service, ..)| service == "posebus/fused/pointer")
        .collect();
    assert_eq!(pointer.len(), first.len());
    assert_eq!(pointer[10].2, Sample::Fused(Box::new(first[10])));
    assert_eq!(
        poses.len(),
        2 * first.len(),
        "the pointer's and the patient's"
    );
}

#[test]
fn a_chunk_with_a_garbage_length_is_skipped_through_the_chunk_index() {
    let samples = session(2.0);
    let (_dir, path) = temp("framing.mcap");
    write(&path, &samples, small_chunks());
    let (_, intact) = read_back(&path);
    let mut bytes = std::fs::read(&path).unwrap();
    // The second chunk's length field: a length beyond the end of the file.
    let mut offset = 8;
    let mut chunks = 0;
    loop {
        let opcode = bytes[offset];
        let len = u64::from_le_bytes(bytes[offset + 1..offset + 9].try_into().unwrap()) as usize;
        if opcode == 0x06 {
            chunks += 1;
            if chunks == 2 {
                break;
            }
        }
        offset += 9 + len;
    }
    bytes[offset + 1..offset + 9].copy_from_slice(&(1u64 << 40).to_le_bytes());
    std::fs::write(&path, &bytes).unwrap();
    let (back, report) = read_back(&path);
    assert_eq!(
        report.chunks_read,
        intact.chunks_read - 1,
        "{:?}",
        report.problems
    );
    assert!(
        matches!(
            &report.problems[..],
            [Problem::CorruptRecord { offset: at, .. }] if *at as usize == offset
        ),
        "{:?}",
        report.problems
    );
    assert!(
        report.finalized,
        "the rest of the file, summary included, is read"
    );
    let mut rest = samples.iter();
    for sample in &back {
        assert!(rest.any(|s| s == sample));
    }
}

// Crafted chunks: lengths and sizes that claim more than the file holds.

fn record(opcode: u8, body: &[u8]) -> Vec<u8> {
    let mut out = vec![opcode];
    out.extend_from_slice(&(body.len() as u64).to_le_bytes());
    out.extend_from_slice(body);
    out
}

fn string(s: &str) -> Vec<u8> {
    let mut out = (s.len() as u32).to_le_bytes().to_vec();
    out.extend_from_slice(s.as_bytes());
    out
}

/// A chunk record: `records` compressed with `compression` ("" or "zstd"), announcing
/// `uncompressed_size` and `crc`.
fn chunk(records: &[u8], compression: &str, uncompressed_size: u64, crc: u32) -> Vec<u8> {
    let data = match compression {
        "" => records.to_vec(),
        "zstd" => zstd::bulk::compress(records, 3).unwrap(),
        other => panic!("{other}"),
    };
    let mut body = Vec::new();
    for v in [0u64, 0, uncompressed_size] {
        body.extend_from_slice(&v.to_le_bytes());
    }
    body.extend_from_slice(&crc.to_le_bytes());
    body.extend_from_slice(&string(compression));
    body.extend_from_slice(&(data.len() as u64).to_le_bytes());
    body.extend_from_slice(&data);
    record(0x06, &body)
}

/// A file: the magic, a header, `bad`, then a good uncompressed chunk with one message.
fn crafted(bad: &[u8]) -> Vec<u8> {
    let mut file = b"\x89MCAP0\r\n".to_vec();
    file.extend(record(0x01, &[string(""), string("crafted")].concat()));
    file.extend_from_slice(bad);
    let mut schema = 1u16.to_le_bytes().to_vec();
    schema.extend(
        [
            string("s"),
            string("json"),
            2u32.to_le_bytes().to_vec(),
            b"{}".to_vec(),
        ]
        .concat(),
    );
    let mut channel = [1u16.to_le_bytes(), 1u16.to_le_bytes()].concat();
    channel.extend([string("t"), string("json"), 0u32.to_le_bytes().to_vec()].concat());
    let mut message = 1u16.to_le_bytes().to_vec();
    message.extend_from_slice(&0u32.to_le_bytes());
    message.extend_from_slice(&5u64.to_le_bytes());
    message.extend_from_slice(&5u64.to_le_bytes());
    message.extend_from_slice(b"{}");
    let records = [
        record(0x03, &schema),
        record(0x04, &channel),
        record(0x05, &message),
    ]
    .concat();
    file.extend(chunk(
        &records,
        "",
        records.len() as u64,
        crc32fast::hash(&records),
    ));
    file
}

#[test]
fn crafted_lengths_in_chunks_are_refused_without_allocating_them() {
    // A record inside the chunk that claims 2^40 bytes, or nearly 2^64.
    let mut cases: Vec<(String, Vec<u8>, &str)> = Vec::new();
    for compression in ["", "zstd"] {
        for claimed in [1u64 << 40, u64::MAX - 3, 65] {
            let mut records = vec![0x05];
            records.extend_from_slice(&claimed.to_le_bytes());
            records.extend_from_slice(&[0; 64]);
            let crc = crc32fast::hash(&records);
            cases.push((
                format!("{compression:?} record of {claimed} bytes"),
                chunk(&records, compression, records.len() as u64, crc),
                "claims",
            ));
        }
    }
    let records = [0u8; 64];
    let crc = crc32fast::hash(&records);
    cases.push((
        "zstd chunk announcing 2^62 bytes".into(),
        chunk(&records, "zstd", 1 << 62, crc),
        "announces",
    ));
    cases.push((
        "zstd chunk holding more than it announces".into(),
        chunk(&records, "zstd", 32, crc),
        "announces 32 uncompressed bytes and holds",
    ));
    cases.push((
        "chunk without a CRC".into(),
        chunk(&records, "zstd", 64, 0),
        "no CRC",
    ));
    cases.push((
        "zstd chunk with a wrong CRC".into(),
        chunk(&records, "zstd", 64, crc ^ 1),
        "CRC mismatch",
    ));
    let (_dir, path) = temp("crafted.mcap");
    for (what, bad, reason) in cases {
        std::fs::write(&path, crafted(&bad)).unwrap();
        let report = scan(&path, Strictness::Lenient, |_| true).unwrap();
        match &report.problems[..] {
            [
                Problem::CorruptChunk { reason: why, .. },
                Problem::Truncated { .. },
            ] => {
                assert!(why.contains(reason), "{what}: {why}");
            }
            other => panic!("{what}: {other:?}"),
        }
        assert_eq!(
            report.chunks_read, 1,
            "{what}: the good chunk after it is read"
        );
        assert_eq!(report.messages, 1, "{what}");
        let text = posebus_record::inspect::inspect(&path).unwrap().render();
        assert!(text.contains("corrupt chunk"), "{what}: {text}");
    }
}

#[test]
fn a_string_longer_than_its_record_is_refused_without_allocating_it() {
    let (_dir, path) = temp("string.mcap");
    let mut body = 0xffff_fff0u32.to_le_bytes().to_vec();
    body.extend_from_slice(b"posebus!");
    let mut file = b"\x89MCAP0\r\n".to_vec();
    file.extend(record(0x01, &body));
    // A summary-section record whose length is near 2^64 (the chunk index lookup).
    let summary_start = file.len() as u64;
    file.push(0x08);
    file.extend_from_slice(&u64::MAX.to_le_bytes());
    let mut footer = summary_start.to_le_bytes().to_vec();
    footer.extend_from_slice(&[0; 12]);
    file.extend(record(0x02, &footer));
    file.extend_from_slice(b"\x89MCAP0\r\n");
    std::fs::write(&path, &file).unwrap();
    let report = scan(&path, Strictness::Lenient, |_| true).unwrap();
    match &report.problems[0] {
        Problem::CorruptRecord {
            opcode: 0x01,
            reason,
            ..
        } => {
            assert!(reason.contains("claims 4294967280 bytes"), "{reason}")
        }
        other => panic!("{other:?}"),
    }
    assert!(!report.finalized);
}
