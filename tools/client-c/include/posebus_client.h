/* posebus client for C and C++: read a tool's fused poses from shared memory.
 * Link with libposebus_client (target/<profile>/libposebus_client.so or .a).
 * Thread safety: a reader is used by one thread at a time (readers of different threads
 * are independent); posebus_last_error() is per thread. */

#ifndef POSEBUS_CLIENT_H
#define POSEBUS_CLIENT_H

/* Generated from the posebus-client-c crate by cbindgen. Do not edit: run
   POSEBUS_UPDATE_HEADER=1 cargo test -p posebus-client-c --test c_header */

#include <stddef.h>
#include <stdint.h>
#include "posebus_schema.h"

// What a call did.
typedef enum PosebusResult {
  // Done: `out` holds the reading.
  POSEBUS_RESULT_OK = 0,
  // No pose has arrived yet: `out` is untouched.
  POSEBUS_RESULT_NO_POSE = 1,
  // `latest_valid`: the newest pose may not be acted on now; `out` holds it, with its
  // `freshness` saying why.
  POSEBUS_RESULT_NOT_VALID = 2,
  // `wait_next`: no new pose within the timeout; `out` is untouched.
  POSEBUS_RESULT_TIMEOUT = 3,
  // A null pointer, or a tool name that is not UTF-8 or not a posebus name.
  POSEBUS_RESULT_INVALID_ARGUMENT = -1,
  // The tool's channel cannot be opened (see [`posebus_last_error`]).
  POSEBUS_RESULT_OPEN_FAILED = -2,
  // Receiving or waiting failed (the shared-memory connection broke, or a signal).
  POSEBUS_RESULT_RECEIVE_FAILED = -3,
  // A bug in the library (a panic, caught): the reader should be closed.
  POSEBUS_RESULT_INTERNAL = -4,
} PosebusResult;

// How usable a reading is now (the Rust client's `Freshness`).
typedef enum PosebusFreshness {
  // May be acted on now.
  POSEBUS_FRESHNESS_VALID = 0,
  // Marked valid, but its newest measurement is older than K now.
  POSEBUS_FRESHNESS_STALE = 1,
  // Not marked valid by the engine (see `pose.status`).
  POSEBUS_FRESHNESS_INVALID = 2,
  // Stamped by another clock: its measurement time is in this process's future.
  POSEBUS_FRESHNESS_FROM_THE_FUTURE = 3,
  // Fused from data the reader does not accept (see `accepted_provenance`).
  POSEBUS_FRESHNESS_NOT_ACCEPTED = 4,
  // `reference_freshness` of a tool that names no reference.
  POSEBUS_FRESHNESS_NO_REFERENCE = 5,
} PosebusFreshness;

// An open reader of one tool's fused poses (opaque).
typedef struct PosebusReader PosebusReader;

// How a reader is opened. All zero: the defaults.
typedef struct PosebusReaderOptions {
  // Provenance bits accepted (`POSEBUS_PROVENANCE_*` of `posebus_schema.h`); 0: live
  // devices only. A simulated deployment's consumer accepts `LIVE | EMULATED |
  // SIMULATED`.
  uint32_t accepted_provenance;
  // Poses queued between calls; 0: one (a latest-value reader). At most 512.
  uint32_t queue;
  // The consumer's own bound on K, ns; 0: the engine's alone.
  uint64_t max_valid_for_ns;
} PosebusReaderOptions;

// One reading: the pose as published, when it was received and read, and how usable it is.
typedef struct PosebusReading {
  // The pose, copied out of shared memory.
  PosebusFusedPose pose;
  // When this process received it (`CLOCK_MONOTONIC`, ns).
  uint64_t received_ns;
  // When this reading was made (ns).
  uint64_t read_ns;
  // Age of its newest measurement at `read_ns`, ns.
  uint64_t age_ns;
  // A [`PosebusFreshness`].
  uint32_t freshness;
  // 1 when it arrived since the previous call, 0 for the same pose again.
  uint32_t is_new;
  // A [`PosebusFreshness`] of `pose.reference` (the tool relative to its reference tool,
  // judged on the older of the two measurements); `NoReference` without one.
  uint32_t reference_freshness;
  // Zero (keeps the layout 8-byte aligned).
  uint32_t reserved;
} PosebusReading;

#ifdef __cplusplus
extern "C" {
#endif // __cplusplus

// Opens a reader of `tool`'s fused poses (`posebus/fused/<tool>`) in the namespace of
// `POSEBUS_IPC_PREFIX` (as every posebus process). `options` may be null (the defaults).
//
// # Safety
// `tool` is a NUL-terminated string; `options` is null or points to options; `out` points
// to a writable pointer, which receives the reader on [`PosebusResult::Ok`].
enum PosebusResult posebus_reader_open(const char *tool,
                                       const struct PosebusReaderOptions *options,
                                       struct PosebusReader **out);

// Opens a reader of `tool` of the remote deployment `deployment`, as the Zenoh bridge
// importing it republishes it on this host (`posebus/remote/<deployment>/fused/<tool>`,
// every stamp in this host's clock, K shortened by the bound on the clock's error): read
// and judged as a local tool is. `options` may be null.
//
// # Safety
// `deployment` and `tool` are NUL-terminated strings; `options` is null or points to
// options; `out` points to a writable pointer, which receives the reader on
// [`PosebusResult::Ok`].
enum PosebusResult posebus_reader_open_remote(const char *deployment,
                                              const char *tool,
                                              const struct PosebusReaderOptions *options,
                                              struct PosebusReader **out);

// The newest pose received so far, judged now; never blocks. [`PosebusResult::NoPose`]
// when none has arrived.
//
// # Safety
// `reader` is an open reader used by no other thread meanwhile; `out` is writable.
enum PosebusResult posebus_reader_latest(struct PosebusReader *reader, struct PosebusReading *out);

// The newest pose, [`PosebusResult::Ok`] only if it may be acted on now;
// [`PosebusResult::NotValid`] (with the reading in `out`, its `freshness` saying why)
// otherwise, [`PosebusResult::NoPose`] when none has arrived.
//
// # Safety
// As [`posebus_reader_latest`].
enum PosebusResult posebus_reader_latest_valid(struct PosebusReader *reader,
                                               struct PosebusReading *out);

// Waits until a pose newer than the last one returned arrives (then
// [`PosebusResult::Ok`]), or `timeout_ns` passes ([`PosebusResult::Timeout`]).
//
// # Safety
// As [`posebus_reader_latest`].
enum PosebusResult posebus_reader_wait_next(struct PosebusReader *reader,
                                            uint64_t timeout_ns,
                                            struct PosebusReading *out);

// Fusion processes publishing this tool now (0: nobody fuses it); 0 for a null reader.
//
// # Safety
// `reader` is null or an open reader used by no other thread meanwhile.
size_t posebus_reader_publishers(const struct PosebusReader *reader);

// Closes a reader (null: nothing). It must not be used afterwards.
//
// # Safety
// `reader` is null or an open reader that no other thread uses.
void posebus_reader_close(struct PosebusReader *reader);

// Why the last failed call of this thread failed (empty if none did). The text stays valid
// until this thread's next failing call.
const char *posebus_last_error(void);

// The posebus clock (`CLOCK_MONOTONIC`), ns: the clock every stamp is in.
uint64_t posebus_now_ns(void);

// The size of [`PosebusReading`] in this library, bytes: a binding that lays the struct out
// itself (Python's ctypes) checks it before the first call.
size_t posebus_reading_size(void);

#ifdef __cplusplus
}  // extern "C"
#endif  // __cplusplus

#endif  /* POSEBUS_CLIENT_H */
