//! Harness for posebus's cross-process tests: every test gets its own iceoryx2 namespace,
//! starts the real binaries in it, and removes the namespace's files at the end.
//!
//! The binaries must be built first (`cargo build --workspace --all-targets`; the project's
//! test command does it): the tests find them next to the test executable's directory.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

pub mod faults;
pub mod layers;
pub mod ndi;

use posebus_rt::{DeadlineLoop, RealtimeRequest, realtime};
use posebus_transport::Node;

/// The directory holding the workspace's binaries (`target/<profile>`).
pub fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    // target/<profile>/deps/<test> -> target/<profile>
    exe.parent()
        .and_then(|deps| deps.parent())
        .expect("target directory")
        .to_path_buf()
}

/// The path of a workspace binary; panics with instructions if it was not built.
pub fn bin(name: &str) -> PathBuf {
    let path = bin_dir().join(name);
    assert!(
        path.exists(),
        "{} is not built: run `cargo build --workspace --all-targets` before the tests (`./dev test` does)",
        path.display()
    );
    path
}

/// The workspace's root folder.
pub fn workspace() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Compiles the C client's example `example` (`tools/client-c/examples`) with `compiler`
/// and `std` into `out`, linked to the workspace's `libposebus_client.so`.
pub fn compile_client_example(compiler: &str, std: &str, example: &str, out: &Path) {
    let lib = bin_dir();
    assert!(
        lib.join("libposebus_client.so").exists(),
        "{} has no libposebus_client.so: build the workspace first",
        lib.display()
    );
    let root = workspace();
    let output = Command::new(compiler)
        .args([std, "-O2", "-Wall", "-Wextra", "-Werror"])
        .arg(root.join("tools/client-c/examples").join(example))
        .arg("-I")
        .arg(root.join("tools/client-c/include"))
        .arg("-I")
        .arg(root.join("shm-schema/schema/include"))
        .arg("-L")
        .arg(&lib)
        .arg("-lposebus_client")
        .arg(format!("-Wl,-rpath,{}", lib.display()))
        .arg("-o")
        .arg(out)
        .output()
        .unwrap_or_else(|e| panic!("{compiler}: {e}"));
    assert!(
        output.status.success(),
        "{compiler} {example}: {}",
        String::from_utf8_lossy(&output.stderr)
    );
}

/// A deployment of one tool `tool` (three markers) seen by a simulated optical tracker,
/// followed by `tables` (TOML: `[bridge]`, `[engine]`, ...).
pub fn one_tool_deployment(tool: &str, tables: &str) -> String {
    format!(
        "[[devices]]\nname = \"optical\"\nkind = \"optical\"\ndriver = \"sim\"\n\
         [[tools]]\nname = \"{tool}\"\noptical_device = \"optical\"\n\
         markers_mm = [[0, 0, 0], [0, 50, 0], [25, 100, 0]]\n[scene]\n{tables}\n"
    )
}

/// A valid pose of `tool`, fully optical, with K = 50 ms, measured, ticked and posed at
/// `t_ns`, of the data `provenance` names: what a test publishes in the fusion's place.
pub fn valid_pose(tool: &str, provenance: u32, t_ns: u64) -> posebus_shm_schema::FusedPose {
    let mut pose = posebus_shm_schema::FusedPose::EMPTY;
    pose.tool = posebus_shm_schema::Name::new(tool).expect("a short tool name");
    pose.status = posebus_shm_schema::status::FULL_OPTICAL;
    pose.valid = 1;
    pose.provenance = provenance;
    pose.valid_for_ns = 50_000_000;
    pose.t_meas_ns = t_ns;
    pose.t_tick_ns = t_ns;
    pose.t_pose_ns = t_ns;
    pose
}

/// The embedded default deployment with its devices played by the simulator directly; see
/// [`direct`].
pub fn direct_default_deployment() -> String {
    direct(posebus_config::DEFAULT_DEPLOYMENT)
}

/// Makes the first scene tool of a deployment file (the pointer) visit calibration
/// stations: still for 60 % of each `period_s`, 60 mm apart, turned by up to
/// `rotation_amplitude_deg`.
pub fn visit_stations(file: &mut toml::Table, period_s: f64, rotation_amplitude_deg: f64) {
    let pointer = file["scene"]["tools"].as_array_mut().expect("scene tools")[0]
        .as_table_mut()
        .expect("a scene tool table");
    for (key, value) in [
        ("trajectory", toml::Value::from("stations")),
        ("period_s", period_s.into()),
        ("amplitude_mm", 60.into()),
        ("rotation_amplitude_deg", rotation_amplitude_deg.into()),
    ] {
        pointer.insert(key.into(), value);
    }
}

/// The pipeline the side-by-side benches measure a consumer against: the default
/// deployment with the simulator's devices played directly, the ultrasound driver, the
/// fusion and the robot loop, in one namespace.
pub struct BaselinePipeline {
    /// The deployment file the processes run (for the consumer under test too).
    pub config: String,
    _sim: Proc,
    _us: Proc,
    fusion: Proc,
    robot: Proc,
}

/// What a [`BaselinePipeline`] reports when stopped: the fusion loop's wake-up lateness and
/// the robot loop's receive latency, ns.
pub struct BaselineFigures {
    /// Fusion wake-up lateness, median.
    pub fusion_lateness_p50_ns: f64,
    /// Fusion wake-up lateness, 99th percentile.
    pub fusion_lateness_p99_ns: f64,
    /// Robot loop receive latency, median.
    pub receive_p50_ns: f64,
    /// Robot loop receive latency, 99th percentile.
    pub receive_p99_ns: f64,
}

impl BaselinePipeline {
    /// Starts it in `ns`.
    pub fn start(ns: &Namespace) -> Self {
        let config = ns
            .file("direct.toml", &direct_default_deployment())
            .display()
            .to_string();
        let args = ["--config", config.as_str()];
        Self {
            _sim: ns.spawn("posebus-sim", &args),
            _us: ns.spawn("posebus-us", &args),
            fusion: ns.spawn("posebus-fusion", &args),
            robot: ns.spawn("posebus-robot-loop", &args),
            config,
        }
    }

    /// Stops the robot loop and the fusion and reads their figures from their summaries.
    pub fn stop(mut self) -> BaselineFigures {
        let robot = summary_on_stop(&mut self.robot);
        let fusion = summary_on_stop(&mut self.fusion);
        let number = |v: &serde_json::Value| v.as_f64().unwrap_or(f64::NAN);
        BaselineFigures {
            fusion_lateness_p50_ns: number(&fusion["lateness_ns"]["p50"]),
            fusion_lateness_p99_ns: number(&fusion["lateness_ns"]["p99"]),
            receive_p50_ns: number(&robot["receive_latency_ns"]["p50"]),
            receive_p99_ns: number(&robot["receive_latency_ns"]["p99"]),
        }
    }
}

/// Stops a process (SIGTERM) and parses the JSON summary it printed on stdout.
pub fn summary_on_stop(process: &mut Proc) -> serde_json::Value {
    assert!(process.terminate().success(), "{}", process.stderr());
    serde_json::from_str(process.stdout().trim()).expect("a JSON summary")
}

/// A deployment with every device played by the simulator directly (`driver = "sim"`)
/// instead of emulated for the NDI driver: for tests of what lies downstream of the
/// drivers.
pub fn direct(deployment: &str) -> String {
    let mut file: toml::Table = deployment.parse().expect("the deployment parses");
    let devices = file
        .get_mut("devices")
        .and_then(toml::Value::as_array_mut)
        .expect("the default deployment has devices");
    for device in devices.iter_mut().filter_map(toml::Value::as_table_mut) {
        if device.get("kind").and_then(toml::Value::as_str) == Some("ultrasound") {
            // Video devices keep their own driver.
            continue;
        }
        device.insert("driver".into(), "sim".into());
        device.remove("ndi");
        if let Some(sim) = device.get_mut("sim").and_then(toml::Value::as_table_mut) {
            sim.remove("model");
        }
    }
    toml::to_string(&file).expect("a deployment serializes")
}

/// A unique iceoryx2 namespace for one test. Its files are removed when it is dropped;
/// drop every node and stop every process of the test first (declare it first).
pub struct Namespace {
    /// The iceoryx2 resource prefix (`POSEBUS_IPC_PREFIX` of the test's processes).
    pub prefix: String,
}

impl Namespace {
    /// `posebus calibrate hand-eye --live` of the pointer over 10 stations of the running
    /// deployment `config`, writing the calibration to `out`, giving up after 100 s.
    pub fn live_hand_eye(&self, config: &std::path::Path, out: &std::path::Path) -> Proc {
        self.spawn(
            "posebus",
            &[
                "calibrate",
                "hand-eye",
                "--live",
                "--tool",
                "pointer",
                "--stations",
                "10",
                "--config",
                config.to_str().expect("a UTF-8 path"),
                "--out",
                out.to_str().expect("a UTF-8 path"),
                "--timeout",
                "100",
            ],
        )
    }

    /// A namespace named after the test and this process.
    pub fn new(test: &str) -> Self {
        let prefix = format!("pbt_{test}_{}_", std::process::id());
        posebus_transport::remove_namespace_files(&prefix);
        Self { prefix }
    }

    /// A node of the test process in this namespace.
    pub fn node(&self, name: &str) -> Node {
        posebus_transport::create_node_with_prefix(name, &self.prefix).expect("test node")
    }

    /// A command for a workspace binary running in this namespace.
    pub fn command(&self, binary: &str) -> Command {
        let mut command = Command::new(bin(binary));
        command
            .env(posebus_transport::PREFIX_ENV, &self.prefix)
            .env("RUST_LOG", "info");
        command
    }

    /// Starts a workspace binary in this namespace, capturing its output.
    pub fn spawn(&self, binary: &str, args: &[&str]) -> Proc {
        let mut command = self.command(binary);
        command.args(args);
        Proc::spawn(binary, command)
    }

    /// The path of this test's file `name` under the target directory (where
    /// [`Namespace::file`] writes, and where a process may write a recording).
    pub fn path(&self, name: &str) -> PathBuf {
        let dir = bin_dir().join("test-files");
        std::fs::create_dir_all(&dir).expect("test file directory");
        dir.join(format!("{}{name}", self.prefix))
    }

    /// A file under the target directory for this test (deployment files and the like).
    pub fn file(&self, name: &str, contents: &str) -> PathBuf {
        let path = self.path(name);
        std::fs::write(&path, contents).expect("test file");
        path
    }

    /// The namespace's files currently in `/dev/shm`.
    pub fn shm_files(&self) -> Vec<String> {
        let mut files: Vec<String> = std::fs::read_dir("/dev/shm")
            .into_iter()
            .flatten()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with(&self.prefix))
            .collect();
        files.sort();
        files
    }
}

impl Drop for Namespace {
    fn drop(&mut self) {
        posebus_transport::remove_namespace_files(&self.prefix);
    }
}

/// A child process with its output captured; killed (SIGKILL) when dropped.
pub struct Proc {
    name: String,
    child: Child,
    stdout: Arc<Mutex<String>>,
    stderr: Arc<Mutex<String>>,
    readers: Vec<JoinHandle<()>>,
}

fn capture(
    mut pipe: impl std::io::Read + Send + 'static,
    into: Arc<Mutex<String>>,
) -> JoinHandle<()> {
    std::thread::spawn(move || {
        let mut buffer = [0u8; 4096];
        while let Ok(n) = pipe.read(&mut buffer) {
            if n == 0 {
                break;
            }
            into.lock()
                .unwrap()
                .push_str(&String::from_utf8_lossy(&buffer[..n]));
        }
    })
}

impl Proc {
    /// Starts `command`, capturing stdout and stderr.
    pub fn spawn(name: &str, mut command: Command) -> Self {
        command
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        let mut child = command
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {name}: {e}"));
        let stdout = Arc::new(Mutex::new(String::new()));
        let stderr = Arc::new(Mutex::new(String::new()));
        let readers = vec![
            capture(child.stdout.take().unwrap(), Arc::clone(&stdout)),
            capture(child.stderr.take().unwrap(), Arc::clone(&stderr)),
        ];
        Self {
            name: name.to_string(),
            child,
            stdout,
            stderr,
            readers,
        }
    }

    /// The process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// What it printed on stdout so far.
    pub fn stdout(&self) -> String {
        self.stdout.lock().unwrap().clone()
    }

    /// What it printed on stderr so far.
    pub fn stderr(&self) -> String {
        self.stderr.lock().unwrap().clone()
    }

    /// Sends a signal.
    pub fn signal(&self, signal: libc::c_int) {
        // SAFETY: kill with our child's pid.
        unsafe { libc::kill(self.child.id() as libc::pid_t, signal) };
    }

    /// Kills it with SIGKILL (no chance to clean up) and reaps it.
    pub fn kill9(&mut self) {
        self.signal(libc::SIGKILL);
        let _ = self.child.wait();
    }

    /// Waits up to `timeout` for it to exit.
    pub fn wait_timeout(&mut self, timeout: Duration) -> Option<ExitStatus> {
        let start = Instant::now();
        loop {
            if let Some(status) = self.child.try_wait().expect("try_wait") {
                // Let the readers collect the last output.
                for reader in self.readers.drain(..) {
                    let _ = reader.join();
                }
                return Some(status);
            }
            if start.elapsed() >= timeout {
                return None;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Sends SIGTERM and waits up to 10 s for a clean exit; panics (with its stderr) if it
    /// does not exit.
    pub fn terminate(&mut self) -> ExitStatus {
        self.signal(libc::SIGTERM);
        match self.wait_timeout(Duration::from_secs(10)) {
            Some(status) => status,
            None => panic!(
                "{} did not stop within 10 s of SIGTERM; stderr:\n{}",
                self.name,
                self.stderr()
            ),
        }
    }

    /// Whether it still runs.
    pub fn running(&mut self) -> bool {
        self.child.try_wait().expect("try_wait").is_none()
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if self.running() {
            self.kill9();
        }
    }
}

/// Aborts the whole test process if a test runs longer than its limit (a hung child or a
/// deadlock must fail the run, not stall CI).
///
/// It also keeps the tests of one process that hold one from running beside a test that
/// must run alone ([`Watchdog::start_alone`]): a real-time CPU hog would starve every other
/// test's pinned real-time fusion.
pub struct Watchdog {
    done: Option<mpsc::Sender<()>>,
    _share: Share,
}

/// How a test shares the machine with the others of its process.
enum Share {
    Beside(#[allow(dead_code)] std::sync::RwLockReadGuard<'static, ()>),
    Alone(#[allow(dead_code)] std::sync::RwLockWriteGuard<'static, ()>),
}

/// Held shared by every test with a [`Watchdog`], exclusively by one that runs alone.
static MACHINE: std::sync::RwLock<()> = std::sync::RwLock::new(());

impl Watchdog {
    /// Starts a watchdog for `what` that fires after `limit` (counted once no test that
    /// runs alone is running).
    pub fn start(what: &str, limit: Duration) -> Self {
        let share = Share::Beside(MACHINE.read().unwrap_or_else(|e| e.into_inner()));
        Self::arm(what, limit, share)
    }

    /// [`Watchdog::start`] for a test that disturbs the others (a real-time CPU hog): it
    /// waits until the running tests with a watchdog are done, and they wait for it.
    pub fn start_alone(what: &str, limit: Duration) -> Self {
        let share = Share::Alone(MACHINE.write().unwrap_or_else(|e| e.into_inner()));
        Self::arm(what, limit, share)
    }

    fn arm(what: &str, limit: Duration, share: Share) -> Self {
        let (done, wait) = mpsc::channel::<()>();
        let what = what.to_string();
        std::thread::spawn(move || {
            if let Err(mpsc::RecvTimeoutError::Timeout) = wait.recv_timeout(limit) {
                eprintln!("watchdog: {what} ran longer than {limit:?}; aborting");
                std::process::abort();
            }
        });
        Self {
            done: Some(done),
            _share: share,
        }
    }
}

impl Drop for Watchdog {
    fn drop(&mut self) {
        self.done.take();
    }
}

/// A TCP port of the loopback address nobody listens on now.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

/// Polls `condition` every 10 ms until it holds or `timeout` passes.
pub fn wait_until(timeout: Duration, mut condition: impl FnMut() -> bool) -> bool {
    let start = Instant::now();
    while start.elapsed() < timeout {
        if condition() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    condition()
}

/// A bare deadline loop running beside a test: the share of its periods it manages to run
/// is what this machine allows a loop of that kind in the same window, the baseline a
/// process's rate is judged against (the hypervisor of a shared VM stalls every vCPU, and
/// another job may be using the cores).
pub struct ReferenceLoop {
    stop: Arc<AtomicBool>,
    ticks: Arc<AtomicU64>,
    skipped: Arc<AtomicU64>,
    thread: Option<JoinHandle<()>>,
}

impl ReferenceLoop {
    /// A 1 kHz loop under `SCHED_FIFO` where permitted, like the fusion's: the baseline of a
    /// real-time loop.
    pub fn start() -> Self {
        Self::spawn(1_000_000, true)
    }

    /// A loop at `rate_hz` with the default scheduler, like a driver's or a server's: the
    /// baseline of an ordinary process, which also shares the cores with everything else.
    pub fn ordinary(rate_hz: f64) -> Self {
        Self::spawn((1e9 / rate_hz) as u64, false)
    }

    fn spawn(period_ns: u64, fifo: bool) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let ticks = Arc::new(AtomicU64::new(0));
        let skipped = Arc::new(AtomicU64::new(0));
        let (s, t, k) = (Arc::clone(&stop), Arc::clone(&ticks), Arc::clone(&skipped));
        let thread = std::thread::spawn(move || {
            if fifo {
                realtime::apply(&RealtimeRequest {
                    fifo_priority: Some(80),
                    ..Default::default()
                });
            }
            let mut lp = DeadlineLoop::starting_now(period_ns);
            while let Some(tick) = lp.wait(&s) {
                t.fetch_add(1, Ordering::Relaxed);
                k.fetch_add(tick.skipped, Ordering::Relaxed);
            }
        });
        Self {
            stop,
            ticks,
            skipped,
            thread: Some(thread),
        }
    }

    /// Stops the loop; returns the share of periods it ran (0..=1).
    pub fn finish(mut self) -> f64 {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
        let ticks = self.ticks.load(Ordering::Relaxed) as f64;
        ticks / (ticks + self.skipped.load(Ordering::Relaxed) as f64).max(1.0)
    }
}

/// A benchmark's numeric option: the value after `name` in `args`, or `default`.
///
/// # Panics
/// When the value is not a number (a benchmark's usage error).
pub fn bench_arg(args: &[String], name: &str, default: u64) -> u64 {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .map(|v| {
            v.parse()
                .unwrap_or_else(|_| panic!("{name} takes a number, not {v:?}"))
        })
        .unwrap_or(default)
}
