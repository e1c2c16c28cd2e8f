"""posebus for Python: read a tool's fused poses from shared memory.

    import posebus
    with posebus.Reader("pointer") as reader:
        pose = reader.latest_valid()          # None unless it may be acted on now
        if pose is not None:
            print(pose.position_mm, pose.orientation_wxyz, pose.age_ns)
        pose = reader.wait_next(timeout=0.1)  # the next new pose, or None

The reader is the C ABI client, ``libposebus_client`` (built by the posebus workspace into
``target/<profile>/``), loaded with ctypes: found through ``POSEBUS_CLIENT_LIB`` (the
library's path), else beside this package, else on the system's library path. Validity is
judged by the library with this process's clock at the call, as the Rust client judges it:
the engine marked the pose valid, its newest measurement is younger than the engine's K and
the reader's own ``max_valid_for`` bound, it was stamped by this host's clock, and its
provenance is accepted (by default only live devices). Arrays are numpy arrays, copies of
the pose. A reader is used by one thread at a time. ``POSEBUS_IPC_PREFIX`` selects the
namespace, as for every posebus process.
"""

import ctypes
import ctypes.util
import os
from pathlib import Path

import numpy as np

__all__ = ["Pose", "PosebusError", "Reader", "PROVENANCE"]

NAME_LEN = 32
STATE_DIM = 12

#: Provenance bits (``posebus_schema.h``'s ``POSEBUS_PROVENANCE_*``).
PROVENANCE = {"live": 0x1, "emulated": 0x2, "simulated": 0x4, "replay": 0x8}

_RESULT_OK, _NO_POSE, _NOT_VALID, _TIMEOUT = 0, 1, 2, 3
_FRESHNESS = {0: "valid", 1: "stale", 2: "invalid", 3: "from_the_future", 4: "not_accepted"}
_NO_REFERENCE = 5


class _Name(ctypes.Structure):
    _fields_ = [("bytes", ctypes.c_uint8 * NAME_LEN)]


class _Pose(ctypes.Structure):
    _fields_ = [("position_mm", ctypes.c_double * 3), ("orientation_wxyz", ctypes.c_double * 4)]


class _ReferencePose(ctypes.Structure):
    _fields_ = [
        ("reference", _Name),
        ("reference_from_tool", _Pose),
        ("covariance", ctypes.c_double * 36),
        ("t_meas_ns", ctypes.c_uint64),
        ("valid", ctypes.c_uint32),
        ("status", ctypes.c_uint32),
    ]


class _FusedPose(ctypes.Structure):
    _fields_ = [
        ("seq", ctypes.c_uint64),
        ("t_pose_ns", ctypes.c_uint64),
        ("t_tick_ns", ctypes.c_uint64),
        ("t_publish_ns", ctypes.c_uint64),
        ("t_meas_ns", ctypes.c_uint64),
        ("t_arrival_ns", ctypes.c_uint64),
        ("device_frame", ctypes.c_uint64),
        ("measurement_age_ns", ctypes.c_uint64),
        ("valid_for_ns", ctypes.c_uint64),
        ("tracker_from_tool", _Pose),
        ("velocity_mm_s", ctypes.c_double * 3),
        ("angular_velocity_rad_s", ctypes.c_double * 3),
        ("covariance", ctypes.c_double * (STATE_DIM * STATE_DIM)),
        ("em_discrepancy_mm", ctypes.c_double),
        ("em_discrepancy_rad", ctypes.c_double),
        ("tool", _Name),
        ("status", ctypes.c_uint32),
        ("markers_used", ctypes.c_uint32),
        ("markers_total", ctypes.c_uint32),
        ("valid", ctypes.c_uint32),
        ("provenance", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
        ("reference", _ReferencePose),
    ]


class _Reading(ctypes.Structure):
    _fields_ = [
        ("pose", _FusedPose),
        ("received_ns", ctypes.c_uint64),
        ("read_ns", ctypes.c_uint64),
        ("age_ns", ctypes.c_uint64),
        ("freshness", ctypes.c_uint32),
        ("is_new", ctypes.c_uint32),
        ("reference_freshness", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
    ]


class _Options(ctypes.Structure):
    _fields_ = [
        ("accepted_provenance", ctypes.c_uint32),
        ("queue", ctypes.c_uint32),
        ("max_valid_for_ns", ctypes.c_uint64),
    ]


class PosebusError(Exception):
    """A call of the client library failed; the message says why."""


def _library_path():
    explicit = os.environ.get("POSEBUS_CLIENT_LIB")
    if explicit:
        return explicit
    beside = Path(__file__).with_name("libposebus_client.so")
    if beside.exists():
        return str(beside)
    found = ctypes.util.find_library("posebus_client")
    if found:
        return found
    raise PosebusError(
        "libposebus_client not found: set POSEBUS_CLIENT_LIB to target/<profile>/libposebus_client.so"
    )


def _load():
    lib = ctypes.CDLL(_library_path())
    lib.posebus_reader_open.argtypes = [
        ctypes.c_char_p,
        ctypes.POINTER(_Options),
        ctypes.POINTER(ctypes.c_void_p),
    ]
    lib.posebus_reader_open.restype = ctypes.c_int
    lib.posebus_reader_open_remote.argtypes = [
        ctypes.c_char_p,
        ctypes.c_char_p,
        ctypes.POINTER(_Options),
        ctypes.POINTER(ctypes.c_void_p),
    ]
    lib.posebus_reader_open_remote.restype = ctypes.c_int
    for name in ("posebus_reader_latest", "posebus_reader_latest_valid"):
        getattr(lib, name).argtypes = [ctypes.c_void_p, ctypes.POINTER(_Reading)]
        getattr(lib, name).restype = ctypes.c_int
    lib.posebus_reader_wait_next.argtypes = [ctypes.c_void_p, ctypes.c_uint64, ctypes.POINTER(_Reading)]
    lib.posebus_reader_wait_next.restype = ctypes.c_int
    lib.posebus_reader_publishers.argtypes = [ctypes.c_void_p]
    lib.posebus_reader_publishers.restype = ctypes.c_size_t
    lib.posebus_reader_close.argtypes = [ctypes.c_void_p]
    lib.posebus_reader_close.restype = None
    lib.posebus_last_error.argtypes = []
    lib.posebus_last_error.restype = ctypes.c_char_p
    lib.posebus_now_ns.argtypes = []
    lib.posebus_now_ns.restype = ctypes.c_uint64
    lib.posebus_reading_size.argtypes = []
    lib.posebus_reading_size.restype = ctypes.c_size_t
    expected = ctypes.sizeof(_Reading)
    actual = lib.posebus_reading_size()
    if actual != expected:
        raise PosebusError(
            f"libposebus_client's PosebusReading is {actual} bytes, this module's {expected}: "
            "the library and the module come from different posebus versions"
        )
    return lib


_LIB = None


def _lib():
    global _LIB
    if _LIB is None:
        _LIB = _load()
    return _LIB


def now_ns():
    """The posebus clock (``CLOCK_MONOTONIC``), ns: the clock of every stamp."""
    return _lib().posebus_now_ns()


def _name(n):
    return bytes(n.bytes).split(b"\0", 1)[0].decode("utf-8", "replace")


class ReferencePose:
    """The tool relative to its reference tool, judged when it was read.

    ``position_mm`` (3,), ``orientation_wxyz`` (4,) and ``covariance`` (6, 6: position in
    the reference frame, rotation in the tool frame) are numpy arrays; ``valid`` says whether
    it may be acted on now (both poses valid, the older measurement younger than K),
    ``freshness`` why not, ``limited_by`` which pose made it invalid (``"tool"``,
    ``"reference"``).
    """

    __slots__ = (
        "reference", "position_mm", "orientation_wxyz", "covariance", "t_meas_ns",
        "valid_when_published", "freshness", "valid", "limited_by",
    )

    def __init__(self, r, freshness):
        self.reference = _name(r.reference)
        self.position_mm = np.array(r.reference_from_tool.position_mm[:], dtype=np.float64)
        self.orientation_wxyz = np.array(r.reference_from_tool.orientation_wxyz[:], dtype=np.float64)
        self.covariance = np.array(r.covariance[:], dtype=np.float64).reshape(6, 6)
        self.t_meas_ns = r.t_meas_ns
        self.valid_when_published = r.valid == 1
        self.freshness = _FRESHNESS.get(freshness, "invalid")
        self.valid = self.freshness == "valid"
        self.limited_by = [n for bit, n in ((0x2, "tool"), (0x4, "reference")) if r.status & bit]

    def __repr__(self):
        return (
            f"ReferencePose(reference={self.reference!r}, position_mm={self.position_mm.tolist()}, "
            f"orientation_wxyz={self.orientation_wxyz.tolist()}, {self.freshness})"
        )


class Pose:
    """One reading of a fused pose, judged when it was read.

    ``position_mm`` (3,), ``orientation_wxyz`` (4,), ``velocity_mm_s`` (3,),
    ``angular_velocity_rad_s`` (3,) and ``covariance`` (12, 12) are numpy arrays; ``valid``
    says whether it may be acted on now, ``freshness`` why not (``"valid"``, ``"stale"``,
    ``"invalid"``, ``"from_the_future"``, ``"not_accepted"``). ``reference`` is the tool
    relative to its reference tool (a :class:`ReferencePose`), ``None`` without one.
    """

    __slots__ = (
        "tool", "seq", "t_pose_ns", "t_meas_ns", "t_publish_ns", "received_ns", "read_ns",
        "age_ns", "valid_for_ns", "position_mm", "orientation_wxyz", "velocity_mm_s",
        "angular_velocity_rad_s", "covariance", "status", "provenance", "markers_used",
        "markers_total", "valid_when_published", "freshness", "valid", "is_new", "reference",
    )

    def __init__(self, r):
        p = r.pose
        self.tool = _name(p.tool)
        self.seq = p.seq
        self.t_pose_ns = p.t_pose_ns
        self.t_meas_ns = p.t_meas_ns
        self.t_publish_ns = p.t_publish_ns
        self.received_ns = r.received_ns
        self.read_ns = r.read_ns
        self.age_ns = r.age_ns
        self.valid_for_ns = p.valid_for_ns
        self.position_mm = np.array(p.tracker_from_tool.position_mm[:], dtype=np.float64)
        self.orientation_wxyz = np.array(p.tracker_from_tool.orientation_wxyz[:], dtype=np.float64)
        self.velocity_mm_s = np.array(p.velocity_mm_s[:], dtype=np.float64)
        self.angular_velocity_rad_s = np.array(p.angular_velocity_rad_s[:], dtype=np.float64)
        self.covariance = np.array(p.covariance[:], dtype=np.float64).reshape(STATE_DIM, STATE_DIM)
        self.status = p.status
        self.provenance = p.provenance
        self.markers_used = p.markers_used
        self.markers_total = p.markers_total
        self.valid_when_published = p.valid == 1
        self.freshness = _FRESHNESS.get(r.freshness, "invalid")
        self.valid = self.freshness == "valid"
        self.is_new = bool(r.is_new)
        self.reference = (
            None
            if r.reference_freshness == _NO_REFERENCE
            else ReferencePose(p.reference, r.reference_freshness)
        )

    def __repr__(self):
        return (
            f"Pose(tool={self.tool!r}, seq={self.seq}, position_mm={self.position_mm.tolist()}, "
            f"orientation_wxyz={self.orientation_wxyz.tolist()}, {self.freshness}, age {self.age_ns} ns)"
        )


class Reader:
    """A reader of one tool's fused poses (``posebus/fused/<tool>``).

    ``accept``: the provenances acted on (names of :data:`PROVENANCE`; by default only
    ``"live"``). ``max_valid_for``: the consumer's own bound on K, seconds. ``queue``: poses
    kept between calls (1: a latest-value reader). ``deployment``: a remote deployment whose
    poses the Zenoh bridge imports onto this host (``posebus/remote/<deployment>/fused/<tool>``,
    stamps in this host's clock).
    """

    def __init__(self, tool, accept=("live",), max_valid_for=None, queue=1, deployment=None):
        try:
            accepted = 0
            for name in accept:
                accepted |= PROVENANCE[name]
        except KeyError as e:
            raise PosebusError(f"unknown provenance {e.args[0]!r}: one of {sorted(PROVENANCE)}") from None
        options = _Options(
            accepted_provenance=accepted,
            queue=int(queue),
            max_valid_for_ns=0 if max_valid_for is None else max(1, int(max_valid_for * 1e9)),
        )
        handle = ctypes.c_void_p()
        lib = _lib()
        if deployment is None:
            result = lib.posebus_reader_open(tool.encode("utf-8"), ctypes.byref(options), ctypes.byref(handle))
        else:
            result = lib.posebus_reader_open_remote(
                deployment.encode("utf-8"), tool.encode("utf-8"), ctypes.byref(options), ctypes.byref(handle)
            )
        if result != _RESULT_OK:
            raise PosebusError(lib.posebus_last_error().decode("utf-8", "replace"))
        self._handle = handle

    def _call(self, function, *args):
        if self._handle is None:
            raise PosebusError("the reader is closed")
        reading = _Reading()
        result = function(self._handle, *args, ctypes.byref(reading))
        if result in (_RESULT_OK, _NOT_VALID):
            return result, Pose(reading)
        if result in (_NO_POSE, _TIMEOUT):
            return result, None
        raise PosebusError(_lib().posebus_last_error().decode("utf-8", "replace"))

    def latest(self):
        """The newest pose received so far, judged now (``None`` if none arrived); never blocks."""
        return self._call(_lib().posebus_reader_latest)[1]

    def latest_valid(self):
        """The newest pose only if it may be acted on now, else ``None``."""
        result, pose = self._call(_lib().posebus_reader_latest_valid)
        return pose if result == _RESULT_OK else None

    def wait_next(self, timeout):
        """The next pose newer than the last one returned, or ``None`` after ``timeout`` s."""
        timeout_ns = max(0, int(timeout * 1e9))
        return self._call(_lib().posebus_reader_wait_next, ctypes.c_uint64(timeout_ns))[1]

    @property
    def publishers(self):
        """Fusion processes publishing this tool now (0: nobody fuses it)."""
        return 0 if self._handle is None else _lib().posebus_reader_publishers(self._handle)

    def close(self):
        """Closes the reader; closing twice does nothing."""
        if self._handle is not None:
            _lib().posebus_reader_close(self._handle)
            self._handle = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass
