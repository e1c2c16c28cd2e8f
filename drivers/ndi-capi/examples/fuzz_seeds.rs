//! Writes seed inputs for the cargo-fuzz targets in `fuzz/`: valid encodings of every
//! command and reply kind, so the fuzzer starts past the CRCs.
//!
//! `cargo run -p posebus-ndi-capi --example fuzz_seeds -- drivers/ndi-capi/fuzz/corpus`

use std::path::Path;

use posebus_ndi_capi::bx::{self, BxHandle, BxReply, MarkerInfo, MarkerPositions};
use posebus_ndi_capi::command::{Baud, CommSettings, Command, PVWR_CHUNK, TrackingPriority};
use posebus_ndi_capi::reply::{PhsrEntry, encode_phsr, encode_text};
use posebus_ndi_capi::tx::{self, TxHandle, TxReply, TxStatus};
use posebus_ndi_capi::{HandleStatus, Transform};

fn main() -> std::io::Result<()> {
    let root = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "drivers/ndi-capi/fuzz/corpus".into());
    let root = Path::new(&root);
    write(root, "command_parse", commands())?;
    write(root, "text_reply", text_replies())?;
    write(root, "tx_reply", tx_replies())?;
    write(root, "bx_reply", bx_replies())?;
    write(root, "rom", roms())?;
    Ok(())
}

fn write(root: &Path, target: &str, seeds: Vec<Vec<u8>>) -> std::io::Result<()> {
    let dir = root.join(target);
    std::fs::create_dir_all(&dir)?;
    for (i, seed) in seeds.iter().enumerate() {
        std::fs::write(dir.join(format!("seed-{i:03}")), seed)?;
    }
    eprintln!("{}: {} seeds", dir.display(), seeds.len());
    Ok(())
}

fn commands() -> Vec<Vec<u8>> {
    let mut commands = vec![
        Command::Init,
        Command::Ver(0),
        Command::Phrq,
        Command::Phf(0x0A),
        Command::Pvwr {
            handle: 0x0A,
            address: 0x0040,
            data: [0x5A; PVWR_CHUNK],
        },
        Command::Phsr(0x02),
        Command::Pinit(0x0A),
        Command::Pena(0x0A, TrackingPriority::Dynamic),
        Command::Tstart {
            reset_frame_counter: true,
        },
        Command::Tstop,
        Command::Bx(0x0801),
        Command::Tx(0x0801),
        Command::Beep(2),
    ];
    commands.extend(
        Baud::ALL
            .into_iter()
            .map(|b| Command::Comm(CommSettings::eight_n_one(b))),
    );
    let mut seeds: Vec<Vec<u8>> = commands.iter().map(Command::to_bytes).collect();
    seeds.extend([
        b"INIT \r".to_vec(),
        b"TSTART 80\r".to_vec(),
        b"PENA 0AS\r".to_vec(),
    ]);
    seeds
}

fn framed(body: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    encode_text(body, &mut out);
    out
}

fn text_replies() -> Vec<Vec<u8>> {
    let phsr = encode_phsr(&[
        PhsrEntry {
            handle: 0x0A,
            status: 0x031,
        },
        PhsrEntry {
            handle: 0x0B,
            status: 0x001,
        },
    ]);
    [
        &b"OKAY"[..],
        b"RESET",
        b"ERROR04",
        b"0A",
        &phsr,
        b"Polaris Vega\nCommon Firmware Version 003\n",
        b"Aurora Control Firmware\n",
    ]
    .into_iter()
    .map(framed)
    .collect()
}

fn transform() -> Transform {
    Transform {
        quaternion: [0.6, -0.8, 0.0, 0.0],
        translation_mm: [12.3, -1500.0, 0.5],
        rms_error_mm: 0.12,
    }
}

fn tx_replies() -> Vec<Vec<u8>> {
    let statuses = [
        TxStatus::Valid(transform()),
        TxStatus::Missing,
        TxStatus::Disabled,
        TxStatus::Unoccupied,
    ];
    let reply = TxReply {
        handles: statuses
            .into_iter()
            .zip(1..)
            .map(|(status, handle)| TxHandle {
                handle,
                status,
                port_status: 0x31,
                frame_number: 0x1234,
            })
            .collect(),
        system_status: 0x40,
    };
    let body = tx::encode(&reply);
    vec![framed(&body), body, tx::encode(&TxReply::default())]
}

fn bx_replies() -> Vec<Vec<u8>> {
    let mut markers = MarkerPositions {
        count: 4,
        out_of_volume: 0b0100,
        ..MarkerPositions::default()
    };
    markers.positions_mm[..4].copy_from_slice(&[[1.0, 2.0, 3.0]; 4]);
    let valid = BxHandle {
        transform: Some(transform()),
        port_status: 0x31,
        frame_number: 77,
        marker_info: Some(MarkerInfo {
            tool_info: 0,
            status: [3; 20],
        }),
        single_stray: Some((1, Some([4.0, 5.0, 6.0]))),
        markers: Some(markers),
        ..BxHandle::new(1, HandleStatus::Valid)
    };
    let reply = BxReply {
        handles: vec![
            valid,
            BxHandle {
                port_status: 0x21,
                ..BxHandle::new(2, HandleStatus::Missing)
            },
            BxHandle::new(3, HandleStatus::Disabled),
        ],
        strays: vec![([7.0, 8.0, 9.0], true), ([0.0; 3], false)],
        system_status: 0x40,
    };
    [0x0001u16, 0x0801, 0x0003, 0x0005, 0x0009, 0x1001, 0x180F]
        .into_iter()
        .map(|options| {
            let mut seed = options.to_le_bytes().to_vec();
            bx::encode(&reply, options, &mut seed);
            seed
        })
        .collect()
}

fn roms() -> Vec<Vec<u8>> {
    let mut file = vec![0u8; 752];
    file[..4].copy_from_slice(b"NDI\0");
    file[300] = 1;
    vec![file, vec![0x40, 0x00, 1, 2, 3], vec![0xC0, 0x03, 0xFF]]
}
