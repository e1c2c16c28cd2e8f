//! The integration tests of posebus-seqfile: the real PLUS recordings, damaged and lying
//! files, NRRD, and generated sequences, in one test binary.

mod alloc;
mod damaged;
mod nrrd;
mod real_files;
mod roundtrip;
mod support;
