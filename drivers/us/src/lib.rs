//! The posebus video driver: ultrasound frames (or any video) from a V4L2 frame grabber, a
//! video file played live, or a synthetic source, through OpenCV. Each frame is stamped
//! with the host clock right after the grab; its measurement time is its capture time
//! (a V4L2 frame's kernel stamp where usable, else that arrival) minus the device's
//! calibrated video latency. It carries the source's frame counter and is written once
//! into a loaned shared-memory slice that any number of consumers read (`posebus/<device>/frames`,
//! header [`UsFrameHeader`](posebus_shm_schema::UsFrameHeader)).
#![deny(missing_docs)]

pub mod driver;
pub mod source;
