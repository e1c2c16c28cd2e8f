"""A whole Combined API session over TCP with PLUS's ndicapi (its Python binding, ndicapy):
the public client library scikit-surgerynditracker and PLUS use. Prints one JSON object.

    python3 ndicapi_session.py HOST PORT ROM [FRAMES]

open, INIT, PHRQ and PVWR of the tool definition, PINIT, PENA, TSTART, BX polls, TSTOP.
"""

import json
import sys
import time

import ndicapy


def command(device, text):
    reply = ndicapy.ndiCommand(device, text)
    error = ndicapy.ndiGetError(device)
    if error != ndicapy.NDI_OKAY:
        raise RuntimeError(f"{text}: {ndicapy.ndiErrorString(error)} (reply {reply!r})")
    return reply


def main():
    host, port, rom = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    frames = int(sys.argv[4]) if len(sys.argv) > 4 else 120
    device = ndicapy.ndiOpenNetwork(host, port)
    if not device:
        raise RuntimeError(f"cannot open {host}:{port}")
    out = {"init": command(device, "INIT:")}
    out["version"] = ndicapy.ndiVER(device, 0).split("\n")[0]
    command(device, "PHRQ:*********1****")
    handle = ndicapy.ndiGetPHRQHandle(device)
    ndicapy.ndiPVWRFromFile(device, handle, rom)
    if ndicapy.ndiGetError(device) != ndicapy.NDI_OKAY:
        raise RuntimeError("PVWR: " + ndicapy.ndiErrorString(ndicapy.ndiGetError(device)))
    command(device, f"PINIT:{handle:02X}")
    command(device, f"PENA:{handle:02X}D")
    command(device, "TSTART:")
    seen, tracked, frame_numbers, positions = 0, 0, [], []
    for _ in range(frames):
        command(device, "BX:0801")
        # The accessors take the handle as one byte, as scikit-surgerynditracker passes it.
        frame_numbers.append(ndicapy.ndiGetBXFrame(device, bytes([handle])))
        transform = ndicapy.ndiGetBXTransform(device, bytes([handle]))
        seen += 1
        if not isinstance(transform, str):
            tracked += 1
            positions.append(list(transform[4:7]))
        time.sleep(1 / 60)
    command(device, "TSTOP:")
    ndicapy.ndiCloseNetwork(device)
    out.update(
        handle=handle,
        polls=seen,
        tracked=tracked,
        first_frame=frame_numbers[0],
        last_frame=frame_numbers[-1],
        positions=positions[:3],
    )
    print(json.dumps(out))


if __name__ == "__main__":
    main()
