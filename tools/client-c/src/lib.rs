//! The posebus client for C and C++: a C ABI over [`posebus_client`]
//! (`libposebus_client.so` / `.a`, header `include/posebus_client.h`).
//!
//! ```c
//! PosebusReader *reader;
//! PosebusReaderOptions options = {0};
//! options.accepted_provenance = POSEBUS_PROVENANCE_LIVE;  // the default: live devices only
//! if (posebus_reader_open("pointer", &options, &reader) != POSEBUS_RESULT_OK) {
//!     fprintf(stderr, "%s\n", posebus_last_error());
//! }
//! PosebusReading r;
//! if (posebus_reader_latest_valid(reader, &r) == POSEBUS_RESULT_OK) {
//!     // r.pose.tracker_from_tool may be acted on now
//! }
//! posebus_reader_close(reader);
//! ```
//!
//! Validity is judged as the Rust client judges it, with this process's clock at the call:
//! a pose is valid now only if the engine marked it valid, its newest measurement is younger
//! than both the engine's K and the consumer's own bound (`max_valid_for_ns`), it was not
//! stamped by another clock, and its provenance is accepted. Every call returns a
//! [`PosebusResult`]; on an error, [`posebus_last_error`] says why.
//!
//! Thread safety: a reader is used by one thread at a time (it is not synchronized); readers
//! opened by different threads are independent. The error message is per thread.
//!
//! The library carries its own copy of iceoryx2: a process that links the Rust posebus
//! crates must not also load it (two copies in one process number their nodes and ports
//! alike and collide). C, C++ and Python consumers load only the library.
#![deny(missing_docs)]

use std::cell::RefCell;
use std::ffi::{CStr, CString, c_char};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::time::Duration;

use posebus_client::{Freshness, PoseReader, PoseReading};
use posebus_shm_schema::{FusedPose, provenance};
use posebus_transport::Node;

/// What a call did.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PosebusResult {
    /// Done: `out` holds the reading.
    Ok = 0,
    /// No pose has arrived yet: `out` is untouched.
    NoPose = 1,
    /// `latest_valid`: the newest pose may not be acted on now; `out` holds it, with its
    /// `freshness` saying why.
    NotValid = 2,
    /// `wait_next`: no new pose within the timeout; `out` is untouched.
    Timeout = 3,
    /// A null pointer, or a tool name that is not UTF-8 or not a posebus name.
    InvalidArgument = -1,
    /// The tool's channel cannot be opened (see [`posebus_last_error`]).
    OpenFailed = -2,
    /// Receiving or waiting failed (the shared-memory connection broke, or a signal).
    ReceiveFailed = -3,
    /// A bug in the library (a panic, caught): the reader should be closed.
    Internal = -4,
}

/// How usable a reading is now (the Rust client's `Freshness`).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PosebusFreshness {
    /// May be acted on now.
    Valid = 0,
    /// Marked valid, but its newest measurement is older than K now.
    Stale = 1,
    /// Not marked valid by the engine (see `pose.status`).
    Invalid = 2,
    /// Stamped by another clock: its measurement time is in this process's future.
    FromTheFuture = 3,
    /// Fused from data the reader does not accept (see `accepted_provenance`).
    NotAccepted = 4,
    /// `reference_freshness` of a tool that names no reference.
    NoReference = 5,
}

/// How a reader is opened. All zero: the defaults.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct PosebusReaderOptions {
    /// Provenance bits accepted (`POSEBUS_PROVENANCE_*` of `posebus_schema.h`); 0: live
    /// devices only. A simulated deployment's consumer accepts `LIVE | EMULATED |
    /// SIMULATED`.
    pub accepted_provenance: u32,
    /// Poses queued between calls; 0: one (a latest-value reader). At most 512.
    pub queue: u32,
    /// The consumer's own bound on K, ns; 0: the engine's alone.
    pub max_valid_for_ns: u64,
}

/// One reading: the pose as published, when it was received and read, and how usable it is.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct PosebusReading {
    /// The pose, copied out of shared memory.
    pub pose: FusedPose,
    /// When this process received it (`CLOCK_MONOTONIC`, ns).
    pub received_ns: u64,
    /// When this reading was made (ns).
    pub read_ns: u64,
    /// Age of its newest measurement at `read_ns`, ns.
    pub age_ns: u64,
    /// A [`PosebusFreshness`].
    pub freshness: u32,
    /// 1 when it arrived since the previous call, 0 for the same pose again.
    pub is_new: u32,
    /// A [`PosebusFreshness`] of `pose.reference` (the tool relative to its reference tool,
    /// judged on the older of the two measurements); `NoReference` without one.
    pub reference_freshness: u32,
    /// Zero (keeps the layout 8-byte aligned).
    pub reserved: u32,
}

/// An open reader of one tool's fused poses (opaque).
pub struct PosebusReader {
    // Dropped before the node it was opened on.
    reader: PoseReader,
    _node: Node,
}

thread_local! {
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
}

fn set_error(message: impl Into<String>) {
    let text = message.into().replace('\0', " ");
    LAST_ERROR.with(|e| *e.borrow_mut() = CString::new(text).unwrap_or_default());
}

/// Runs `body`, turning a panic into [`PosebusResult::Internal`].
fn guard(body: impl FnOnce() -> PosebusResult) -> PosebusResult {
    catch_unwind(AssertUnwindSafe(body)).unwrap_or_else(|_| {
        set_error("internal error (a panic in the posebus client)");
        PosebusResult::Internal
    })
}

fn freshness_of(freshness: Freshness) -> PosebusFreshness {
    match freshness {
        Freshness::Valid => PosebusFreshness::Valid,
        Freshness::Stale { .. } => PosebusFreshness::Stale,
        Freshness::Invalid { .. } => PosebusFreshness::Invalid,
        Freshness::FromTheFuture { .. } => PosebusFreshness::FromTheFuture,
        Freshness::NotAccepted { .. } => PosebusFreshness::NotAccepted,
    }
}

fn fill(reading: &PoseReading, out: &mut PosebusReading) {
    *out = PosebusReading {
        pose: reading.pose,
        received_ns: reading.received_ns,
        read_ns: reading.read_ns,
        age_ns: reading.age_ns(),
        freshness: freshness_of(reading.freshness()) as u32,
        is_new: u32::from(reading.is_new),
        reference_freshness: reading
            .reference_freshness()
            .map_or(PosebusFreshness::NoReference, freshness_of)
            as u32,
        reserved: 0,
    };
}

/// Opens a reader of `tool`'s fused poses (`posebus/fused/<tool>`) in the namespace of
/// `POSEBUS_IPC_PREFIX` (as every posebus process). `options` may be null (the defaults).
///
/// # Safety
/// `tool` is a NUL-terminated string; `options` is null or points to options; `out` points
/// to a writable pointer, which receives the reader on [`PosebusResult::Ok`].
#[unsafe(no_mangle)]
pub unsafe extern "C" fn posebus_reader_open(
    tool: *const c_char,
    options: *const PosebusReaderOptions,
    out: *mut *mut PosebusReader,
) -> PosebusResult {
    // SAFETY: the caller's contract is this function's.
    guard(|| unsafe { open("posebus_reader_open", core::ptr::null(), tool, options, out) })
}

/// Opens a reader of `tool` of the remote deployment `deployment`, as the Zenoh bridge
/// importing it republishes it on this host (`posebus/remote/<deployment>/fused/<tool>`,
/// every stamp in this host's clock, K shortened by the bound on the clock's error): read
/// and judged as a local tool is. `options` may be null.
///
/// # Safety
/// `deployment` and `tool` are NUL-terminated strings; `options` is null or points to
/// options; `out` points to a writable pointer, which receives the reader on
/// [`PosebusResult::Ok`].
#[unsafe(no_mangle)]
pub unsafe extern "C" fn posebus_reader_open_remote(
    deployment: *const c_char,
    tool: *const c_char,
    options: *const PosebusReaderOptions,
    out: *mut *mut PosebusReader,
) -> PosebusResult {
    if deployment.is_null() {
        set_error("posebus_reader_open_remote: a null pointer");
        return PosebusResult::InvalidArgument;
    }
    // SAFETY: the caller's contract is this function's.
    guard(|| unsafe { open("posebus_reader_open_remote", deployment, tool, options, out) })
}

/// The two opens: a local tool when `deployment` is null, else a remote one.
///
/// # Safety
/// As [`posebus_reader_open_remote`], `deployment` null or a NUL-terminated string.
unsafe fn open(
    call: &str,
    deployment: *const c_char,
    tool: *const c_char,
    options: *const PosebusReaderOptions,
    out: *mut *mut PosebusReader,
) -> PosebusResult {
    if tool.is_null() || out.is_null() {
        set_error(format!("{call}: a null pointer"));
        return PosebusResult::InvalidArgument;
    }
    // SAFETY: the caller passes NUL-terminated strings.
    let Ok(tool) = unsafe { CStr::from_ptr(tool) }.to_str() else {
        set_error(format!("{call}: the tool name is not UTF-8"));
        return PosebusResult::InvalidArgument;
    };
    let deployment = if deployment.is_null() {
        None
    } else {
        // SAFETY: as above.
        match unsafe { CStr::from_ptr(deployment) }.to_str() {
            Ok(d) => Some(d),
            Err(_) => {
                set_error(format!("{call}: the deployment name is not UTF-8"));
                return PosebusResult::InvalidArgument;
            }
        }
    };
    // SAFETY: null or valid options, per the contract.
    let options = unsafe { options.as_ref() }.copied().unwrap_or_default();
    if options.queue > 512 {
        set_error(format!(
            "{call}: a queue of {} poses: at most 512",
            options.queue
        ));
        return PosebusResult::InvalidArgument;
    }
    let node = match posebus_transport::create_node("posebus-client-c") {
        Ok(node) => node,
        Err(e) => {
            set_error(format!("cannot create the iceoryx2 node: {e}"));
            return PosebusResult::OpenFailed;
        }
    };
    let queue = options.queue.max(1) as usize;
    let opened = match deployment {
        None => PoseReader::open_with_queue(&node, tool, queue),
        Some(d) => PoseReader::open_remote_with_queue(&node, d, tool, queue),
    };
    let reader = match opened {
        Ok(reader) => reader,
        Err(e) => {
            set_error(format!("cannot open the fused poses of {tool:?}: {e}"));
            return PosebusResult::OpenFailed;
        }
    };
    let accepted = if options.accepted_provenance == 0 {
        provenance::LIVE
    } else {
        options.accepted_provenance
    };
    let mut reader = reader.accepting(accepted);
    if options.max_valid_for_ns > 0 {
        reader = reader.with_max_valid_for(Duration::from_nanos(options.max_valid_for_ns));
    }
    let boxed = Box::new(PosebusReader {
        reader,
        _node: node,
    });
    // SAFETY: `out` points to a writable pointer, per the contract.
    unsafe { *out = Box::into_raw(boxed) };
    PosebusResult::Ok
}

/// The reader and the reading slot of a call, or why not.
///
/// # Safety
/// As the calls that use it: `reader` null or open, `out` null or writable.
unsafe fn arguments<'a>(
    reader: *mut PosebusReader,
    out: *mut PosebusReading,
    call: &str,
) -> Result<(&'a mut PosebusReader, &'a mut PosebusReading), PosebusResult> {
    // SAFETY: null or an open reader and a writable reading, per the calls' contracts.
    match unsafe { (reader.as_mut(), out.as_mut()) } {
        (Some(r), Some(o)) => Ok((r, o)),
        _ => {
            set_error(format!("{call}: a null pointer"));
            Err(PosebusResult::InvalidArgument)
        }
    }
}

/// The newest pose received so far, judged now; never blocks. [`PosebusResult::NoPose`]
/// when none has arrived.
///
/// # Safety
/// `reader` is an open reader used by no other thread meanwhile; `out` is writable.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn posebus_reader_latest(
    reader: *mut PosebusReader,
    out: *mut PosebusReading,
) -> PosebusResult {
    guard(|| {
        // SAFETY: per this function's contract.
        let (r, out) = match unsafe { arguments(reader, out, "posebus_reader_latest") } {
            Ok(a) => a,
            Err(e) => return e,
        };
        // Filled from where the reader keeps it: one copy of the pose.
        match r.reader.try_latest_with(|reading| fill(reading, out)) {
            Ok(Some(())) => PosebusResult::Ok,
            Ok(None) => PosebusResult::NoPose,
            Err(e) => {
                set_error(e.to_string());
                PosebusResult::ReceiveFailed
            }
        }
    })
}

/// The newest pose, [`PosebusResult::Ok`] only if it may be acted on now;
/// [`PosebusResult::NotValid`] (with the reading in `out`, its `freshness` saying why)
/// otherwise, [`PosebusResult::NoPose`] when none has arrived.
///
/// # Safety
/// As [`posebus_reader_latest`].
#[unsafe(no_mangle)]
pub unsafe extern "C" fn posebus_reader_latest_valid(
    reader: *mut PosebusReader,
    out: *mut PosebusReading,
) -> PosebusResult {
    // SAFETY: the same contract.
    match unsafe { posebus_reader_latest(reader, out) } {
        PosebusResult::Ok => {
            // SAFETY: `out` was just written.
            let valid = unsafe { (*out).freshness } == PosebusFreshness::Valid as u32;
            if valid {
                PosebusResult::Ok
            } else {
                PosebusResult::NotValid
            }
        }
        other => other,
    }
}

/// Waits until a pose newer than the last one returned arrives (then
/// [`PosebusResult::Ok`]), or `timeout_ns` passes ([`PosebusResult::Timeout`]).
///
/// # Safety
/// As [`posebus_reader_latest`].
#[unsafe(no_mangle)]
pub unsafe extern "C" fn posebus_reader_wait_next(
    reader: *mut PosebusReader,
    timeout_ns: u64,
    out: *mut PosebusReading,
) -> PosebusResult {
    guard(|| {
        // SAFETY: per this function's contract.
        let (r, out) = match unsafe { arguments(reader, out, "posebus_reader_wait_next") } {
            Ok(a) => a,
            Err(e) => return e,
        };
        match r.reader.wait_next(Duration::from_nanos(timeout_ns)) {
            Ok(Some(reading)) => {
                fill(&reading, out);
                PosebusResult::Ok
            }
            Ok(None) => PosebusResult::Timeout,
            Err(e) => {
                set_error(e.to_string());
                PosebusResult::ReceiveFailed
            }
        }
    })
}

/// Fusion processes publishing this tool now (0: nobody fuses it); 0 for a null reader.
///
/// # Safety
/// `reader` is null or an open reader used by no other thread meanwhile.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn posebus_reader_publishers(reader: *const PosebusReader) -> usize {
    // SAFETY: null or an open reader, per the contract.
    unsafe { reader.as_ref() }.map_or(0, |r| r.reader.publishers())
}

/// Closes a reader (null: nothing). It must not be used afterwards.
///
/// # Safety
/// `reader` is null or an open reader that no other thread uses.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn posebus_reader_close(reader: *mut PosebusReader) {
    if !reader.is_null() {
        // SAFETY: a reader from `posebus_reader_open`, closed once.
        drop(unsafe { Box::from_raw(reader) });
    }
}

/// Why the last failed call of this thread failed (empty if none did). The text stays valid
/// until this thread's next failing call.
#[unsafe(no_mangle)]
pub extern "C" fn posebus_last_error() -> *const c_char {
    LAST_ERROR.with(|e| e.borrow().as_ptr())
}

/// The posebus clock (`CLOCK_MONOTONIC`), ns: the clock every stamp is in.
#[unsafe(no_mangle)]
pub extern "C" fn posebus_now_ns() -> u64 {
    posebus_shm_schema::clock::now_ns()
}

/// The size of [`PosebusReading`] in this library, bytes: a binding that lays the struct out
/// itself (Python's ctypes) checks it before the first call.
#[unsafe(no_mangle)]
pub extern "C" fn posebus_reading_size() -> usize {
    size_of::<PosebusReading>()
}
