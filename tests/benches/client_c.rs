//! The C ABI client's `latest` against the Rust client's on one channel: the same pose read
//! through `libposebus_client.so` (loaded with `dlopen` in a child process, called through
//! its C symbols) and through `posebus_client::PoseReader` (in this process, which
//! publishes). The library carries its own copy of iceoryx2, and two copies in one process
//! collide (both number their nodes and ports from the same start), hence the child. The case
//! measured: nothing new since the last call (a control loop faster than the fusion). Prints
//! the medians over 7 rounds of 200 000 calls and their ratio (target: C at most 1.1 times
//! Rust).
//!
//! Needs the library built in the same profile: `cargo build --release -p posebus-client-c`
//! before `cargo bench -p posebus-tests --bench client_c`.

use std::ffi::{CString, c_char, c_void};
use std::time::Instant;

use posebus_client::PoseReader;
use posebus_shm_schema::{FusedPose, Name, provenance, status};
use posebus_transport::{Publisher, create_node_with_prefix};

const CALLS: u32 = 200_000;
const ROUNDS: usize = 7;

/// `PosebusReaderOptions`.
#[repr(C)]
#[derive(Default)]
struct Options {
    accepted_provenance: u32,
    queue: u32,
    max_valid_for_ns: u64,
}

/// `PosebusReading`: the pose and 32 bytes after it.
#[repr(C)]
struct Reading {
    pose: FusedPose,
    received_ns: u64,
    read_ns: u64,
    age_ns: u64,
    freshness: u32,
    is_new: u32,
    reference_freshness: u32,
    reserved: u32,
}

type Open = unsafe extern "C" fn(*const c_char, *const Options, *mut *mut c_void) -> i32;
type Latest = unsafe extern "C" fn(*mut c_void, *mut Reading) -> i32;
type Close = unsafe extern "C" fn(*mut c_void);
type Size = unsafe extern "C" fn() -> usize;

fn symbol<T: Copy>(library: *mut c_void, name: &str) -> T {
    let c = CString::new(name).unwrap();
    // SAFETY: `library` is a handle from dlopen; the name is NUL-terminated.
    let address = unsafe { libc::dlsym(library, c.as_ptr()) };
    assert!(!address.is_null(), "libposebus_client has no {name}");
    // SAFETY: the symbol is the function of type `T` the header declares.
    unsafe { std::mem::transmute_copy(&address) }
}

fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

/// ns per call of `call`, median over the rounds.
fn time(mut call: impl FnMut()) -> f64 {
    let rounds = (0..ROUNDS)
        .map(|_| {
            let start = Instant::now();
            for _ in 0..CALLS {
                call();
            }
            start.elapsed().as_nanos() as f64 / f64::from(CALLS)
        })
        .collect();
    median(rounds)
}

/// The C side, in a child process: opens a reader through the library once the parent has
/// published, and returns ns per `latest` call.
fn c_latest_ns(path: &std::path::Path) -> f64 {
    let c_path = CString::new(path.to_str().unwrap()).unwrap();
    // SAFETY: a path to a shared library; RTLD_NOW resolves every symbol at once.
    let library = unsafe { libc::dlopen(c_path.as_ptr(), libc::RTLD_NOW) };
    assert!(!library.is_null(), "dlopen {}", path.display());
    let size: Size = symbol(library, "posebus_reading_size");
    // SAFETY: a function without arguments.
    assert_eq!(
        unsafe { size() },
        size_of::<Reading>(),
        "the bench's PosebusReading layout"
    );
    let open: Open = symbol(library, "posebus_reader_open");
    let latest: Latest = symbol(library, "posebus_reader_latest");
    let close: Close = symbol(library, "posebus_reader_close");
    let tool = CString::new("pointer").unwrap();
    let mut reader: *mut c_void = std::ptr::null_mut();
    // SAFETY: valid string, options and out pointer.
    assert_eq!(
        unsafe { open(tool.as_ptr(), &Options::default(), &mut reader) },
        0
    );
    let mut reading = std::mem::MaybeUninit::<Reading>::uninit();
    // The parent publishes once both readers are open.
    let deadline = Instant::now() + std::time::Duration::from_secs(10);
    // SAFETY: an open reader and a writable reading.
    while unsafe { latest(reader, reading.as_mut_ptr()) } != 0 {
        assert!(
            Instant::now() < deadline,
            "the C reader saw no pose in 10 s"
        );
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    let ns = time(|| {
        // SAFETY: as above.
        std::hint::black_box(unsafe { latest(reader, reading.as_mut_ptr()) });
    });
    // SAFETY: the reader is open and used by nobody else.
    unsafe { close(reader) };
    ns
}

fn main() {
    let exe = std::env::current_exe().unwrap();
    let target = exe.parent().and_then(|d| d.parent()).unwrap().to_path_buf();
    let path = target.join("libposebus_client.so");
    if !path.exists() {
        eprintln!(
            "{} is missing: cargo build --release -p posebus-client-c first",
            path.display()
        );
        std::process::exit(2);
    }
    let prefix = format!("posebus_bench_clientc_{}_", std::process::id());
    // SAFETY: set before any other thread of this process reads the environment.
    unsafe { std::env::set_var(posebus_transport::PREFIX_ENV, &prefix) };
    let mut pipe = [0i32; 2];
    // SAFETY: a two-element array for the pipe's ends.
    assert_eq!(unsafe { libc::pipe(pipe.as_mut_ptr()) }, 0);
    // Forked before this process touches iceoryx2, so the child holds only the library's.
    // SAFETY: single-threaded here; the child only runs `c_latest_ns` and exits.
    let child = unsafe { libc::fork() };
    assert!(child >= 0, "fork");
    if child == 0 {
        let ns = c_latest_ns(&path);
        let bytes = ns.to_le_bytes();
        // SAFETY: the pipe's write end and 8 bytes.
        unsafe { libc::write(pipe[1], bytes.as_ptr().cast(), bytes.len()) };
        // SAFETY: ends the child without running the parent's destructors.
        unsafe { libc::_exit(0) };
    }
    let node = create_node_with_prefix("bench", &prefix).unwrap();
    let mut publisher = Publisher::<FusedPose>::open(&node, "posebus/fused/pointer").unwrap();
    let mut pose = FusedPose::EMPTY;
    pose.tool = Name::new("pointer").unwrap();
    pose.status = status::FULL_OPTICAL;
    pose.valid = 1;
    pose.valid_for_ns = u64::MAX / 4;
    pose.provenance = provenance::LIVE;
    let mut rust_reader = PoseReader::open(&node, "pointer").unwrap();
    // The child's reader opens meanwhile (a new subscriber gets no history).
    std::thread::sleep(std::time::Duration::from_secs(1));
    let now = posebus_shm_schema::clock::now_ns();
    pose.t_meas_ns = now;
    pose.t_tick_ns = now;
    publisher.publish(&mut pose).unwrap();
    assert!(
        rust_reader.latest().is_some(),
        "the Rust reader sees the published pose"
    );
    let rust = time(|| {
        std::hint::black_box(rust_reader.latest());
    });
    let mut bytes = [0u8; 8];
    // SAFETY: the pipe's read end and 8 bytes; the child writes them once.
    let read = unsafe { libc::read(pipe[0], bytes.as_mut_ptr().cast(), bytes.len()) };
    let mut status = 0;
    // SAFETY: waits for the forked child.
    unsafe { libc::waitpid(child, &mut status, 0) };
    assert_eq!(read, 8, "the C side reports (child status {status})");
    let c = f64::from_le_bytes(bytes);
    println!(
        "latest, nothing new: C {c:.1} ns, Rust {rust:.1} ns, ratio {:.3} (target at most 1.1)",
        c / rust
    );
    drop(publisher);
}
