//! The NDI driver's reply path allocates nothing of its own: a counting allocator counts
//! every allocation the test thread makes inside `NdiDriver::poll_once` (send the poll, read
//! the reply into the link's buffer, decode it in place, stamp the frame, publish it) over
//! hundreds of polls of an emulated Polaris (BX with marker positions, and TX) and Aurora.
//!
//! iceoryx2 0.10 boxes one small reference count per loaned sample and frees it when the
//! sample is sent: the polls' allocations must be exactly one per published frame, each
//! small and freed within the poll.
//!
//! One test function (this file is its own process): the driver resolves its port under the
//! runtime directory of `POSEBUS_IPC_PREFIX`, set once before any thread starts.

use std::time::Duration;

use posebus_config::Deployment;
use posebus_ndi::driver::NdiDriver;
use posebus_rt::alloc_count::{CountingAllocator, Counts, counted};
use posebus_shm_schema::clock;
use posebus_tests::ndi::{Setup, deployment};
use posebus_tests::{Namespace, Watchdog};

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

#[test]
fn the_ndi_reply_path_allocates_nothing_but_iceoryx2_s_loan_per_frame() {
    let _watchdog = Watchdog::start("ndi no-alloc", Duration::from_secs(180));
    let ns = Namespace::new("ndialloc");
    // SAFETY: no other thread runs yet in this test process (one test function).
    unsafe { std::env::set_var(posebus_transport::PREFIX_ENV, &ns.prefix) };
    let node = ns.node("no-alloc");
    for (reply, device, model) in [
        ("bx", "optical", "polaris"),
        ("tx", "optical", "polaris"),
        ("bx", "em", "aurora"),
    ] {
        let setup = Setup {
            reply,
            ..Setup::default()
        };
        let text = deployment("polaris", &setup);
        let config = ns.file(&format!("{reply}-{device}.toml"), &text);
        let deployment = Deployment::from_toml(&text, "no-alloc.toml").unwrap();
        let link = posebus_config::runtime_dir_for(&ns.prefix).join(format!("{device}-link"));
        let mut emulator = ns.spawn(
            "posebus-sim",
            &[
                "ndi",
                "--model",
                model,
                "--link",
                link.to_str().unwrap(),
                "--device",
                device,
                "--config",
                config.to_str().unwrap(),
            ],
        );
        let mut driver = NdiDriver::open(&node, &deployment, device).unwrap();
        let mut session = None;
        for _ in 0..100 {
            if let Ok(s) = driver.connect() {
                session = Some(s);
                break;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        let mut session = session.unwrap_or_else(|| {
            panic!(
                "{reply} {device}: no session; emulator:\n{}",
                emulator.stderr()
            )
        });
        let (warm_up, measured) = (60, 300);
        let mut total = Counts::default();
        let mut published_before = 0;
        let mut failed = 0;
        for poll in 0..warm_up + measured {
            if poll == warm_up {
                published_before = driver.summary().frames_published;
            }
            let (result, counts) = counted(|| driver.poll_once(&mut session));
            if poll >= warm_up {
                total.add(counts);
            }
            match result {
                Ok(next_poll_ns) => {
                    let now = clock::now_ns();
                    if next_poll_ns > now {
                        std::thread::sleep(Duration::from_nanos(next_poll_ns - now));
                    }
                }
                Err(_) => failed += 1,
            }
        }
        let published = driver.summary().frames_published - published_before;
        session.stop();
        assert!(emulator.terminate().success(), "{}", emulator.stderr());
        eprintln!(
            "{reply} {device}: {measured} polls, {published} frames published, {} allocations",
            total.allocations
        );
        assert!(failed < 10, "{reply} {device}: {failed} polls failed");
        assert!(
            published > measured as u64 / 2,
            "{reply} {device}: only {published} frames published in {measured} polls"
        );
        assert_eq!(
            total.allocations, published,
            "{reply} {device}: allocations in the reply path beyond iceoryx2's one per loaned sample"
        );
        assert_eq!(
            total.deallocations, total.allocations,
            "{reply} {device}: every allocation is freed within its poll"
        );
        assert!(
            total.largest_bytes <= 64,
            "{reply} {device}: iceoryx2's loan block is a small reference count, not {} bytes",
            total.largest_bytes
        );
    }
}
