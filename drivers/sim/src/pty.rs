//! A pseudo-terminal standing in for a serial cable: the emulator holds the master side,
//! the driver opens the slave side through a symbolic link (`--link PATH`), exactly as it
//! would open `/dev/ttyUSB0`.
//!
//! A pseudo-terminal has no line rate of its own, but it keeps the termios settings the
//! driver makes, and the master can read them: the emulator compares the rate the driver
//! set with the rate the device is at, and a mismatch garbles the bytes as a real line
//! would. A pseudo-terminal cannot carry a serial break.

use std::io;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd, RawFd};
use std::path::{Path, PathBuf};

/// The master side of a pseudo-terminal, with the link to its slave side.
pub struct Pty {
    master: OwnedFd,
    /// Held open so the master never sees a hang-up between two driver sessions.
    _slave: OwnedFd,
    slave_path: PathBuf,
    link: PathBuf,
}

fn check(result: libc::c_int) -> io::Result<libc::c_int> {
    if result < 0 {
        Err(io::Error::last_os_error())
    } else {
        Ok(result)
    }
}

impl Pty {
    /// Opens a pseudo-terminal in raw mode and points `link` at its slave side (replacing
    /// an old link atomically).
    ///
    /// # Errors
    /// When no pseudo-terminal can be opened or the link cannot be made.
    pub fn open(link: &Path) -> io::Result<Self> {
        let (mut master, mut slave) = (0, 0);
        // SAFETY: openpty writes two file descriptors; the name, termios and window size
        // arguments may be null.
        check(unsafe {
            libc::openpty(
                &mut master,
                &mut slave,
                std::ptr::null_mut(),
                std::ptr::null(),
                std::ptr::null(),
            )
        })?;
        // SAFETY: both descriptors were just returned by openpty and are owned here alone.
        let (master, slave) =
            unsafe { (OwnedFd::from_raw_fd(master), OwnedFd::from_raw_fd(slave)) };
        let slave_path = std::fs::read_link(format!("/proc/self/fd/{}", slave.as_raw_fd()))?;
        // Raw from the start: no echo or line editing before the driver configures the line.
        // SAFETY: termios is plain data; tcgetattr fills it for a valid descriptor.
        unsafe {
            let mut termios: libc::termios = std::mem::zeroed();
            check(libc::tcgetattr(slave.as_raw_fd(), &mut termios))?;
            libc::cfmakeraw(&mut termios);
            check(libc::tcsetattr(slave.as_raw_fd(), libc::TCSANOW, &termios))?;
            let flags = check(libc::fcntl(master.as_raw_fd(), libc::F_GETFL))?;
            check(libc::fcntl(
                master.as_raw_fd(),
                libc::F_SETFL,
                flags | libc::O_NONBLOCK,
            ))?;
        }
        if let Some(folder) = link.parent().filter(|f| !f.as_os_str().is_empty()) {
            posebus_rt::files::create_private_dir(folder)?;
        }
        let temporary = link.with_extension(format!("link-{}", std::process::id()));
        let _ = std::fs::remove_file(&temporary);
        std::os::unix::fs::symlink(&slave_path, &temporary)?;
        std::fs::rename(&temporary, link)?;
        Ok(Self {
            master,
            _slave: slave,
            slave_path,
            link: link.to_path_buf(),
        })
    }

    /// The slave device (`/dev/pts/N`).
    pub fn slave_path(&self) -> &Path {
        &self.slave_path
    }

    /// The master's descriptor (non-blocking).
    pub fn fd(&self) -> RawFd {
        self.master.as_raw_fd()
    }

    /// The line rate the slave side is set to (the rate the driver chose), bits per second.
    ///
    /// # Errors
    /// When the settings cannot be read.
    pub fn line_rate(&self) -> io::Result<u32> {
        // SAFETY: termios2 is plain data; TCGETS2 fills it for a terminal descriptor.
        unsafe {
            let mut termios: libc::termios2 = std::mem::zeroed();
            check(libc::ioctl(
                self.master.as_raw_fd(),
                libc::TCGETS2,
                &mut termios,
            ))?;
            Ok(termios.c_ospeed)
        }
    }

    /// Reads what the driver wrote (non-blocking: `Ok(0)` when there is nothing).
    ///
    /// # Errors
    /// Read errors other than "would block".
    pub fn read(&self, buffer: &mut [u8]) -> io::Result<usize> {
        // SAFETY: the buffer is valid for `len` bytes.
        let n = unsafe {
            libc::read(
                self.master.as_raw_fd(),
                buffer.as_mut_ptr().cast(),
                buffer.len(),
            )
        };
        transferred(n)
    }

    /// Writes bytes towards the driver; returns how many the terminal took.
    ///
    /// # Errors
    /// Write errors other than "would block".
    pub fn write(&self, bytes: &[u8]) -> io::Result<usize> {
        // SAFETY: the buffer is valid for `len` bytes.
        let n = unsafe { libc::write(self.master.as_raw_fd(), bytes.as_ptr().cast(), bytes.len()) };
        transferred(n)
    }

    /// Waits up to `timeout_ms` for bytes from the driver.
    pub fn wait_readable(&self, timeout: std::time::Duration) {
        wait_readable(&[self.master.as_raw_fd()], timeout);
    }
}

impl Drop for Pty {
    fn drop(&mut self) {
        // Remove the link only if it still points at this terminal (a restarted emulator
        // may have replaced it).
        if std::fs::read_link(&self.link).is_ok_and(|target| target == self.slave_path) {
            let _ = std::fs::remove_file(&self.link);
        }
    }
}

/// Waits up to `timeout` for one of `fds` to be readable (a negative descriptor is
/// ignored).
pub fn wait_readable(fds: &[RawFd], timeout: std::time::Duration) {
    let mut polled: Vec<libc::pollfd> = fds
        .iter()
        .map(|&fd| libc::pollfd {
            fd,
            events: libc::POLLIN,
            revents: 0,
        })
        .collect();
    let timeout = libc::timespec {
        tv_sec: timeout.as_secs() as libc::time_t,
        tv_nsec: libc::c_long::from(timeout.subsec_nanos() as i32),
    };
    // SAFETY: `polled` is a valid array of pollfd for the call's duration; the timeout is a
    // valid timespec and no signal mask is given.
    unsafe {
        libc::ppoll(
            polled.as_mut_ptr(),
            polled.len() as libc::nfds_t,
            &timeout,
            std::ptr::null(),
        );
    }
}

/// The bytes a non-blocking `read`/`write` moved: its result, 0 when the terminal would
/// block or a signal interrupted it.
fn transferred(result: isize) -> io::Result<usize> {
    if let Ok(n) = usize::try_from(result) {
        return Ok(n);
    }
    let error = io::Error::last_os_error();
    match error.kind() {
        io::ErrorKind::WouldBlock | io::ErrorKind::Interrupted => Ok(0),
        _ => Err(error),
    }
}
