"""Cross-check of organflow's MRD codec with the `ismrmrd` PyPI package.

Used by tests/serve_python.rs (skipped there when `import ismrmrd` fails):
  client HOST PORT  streams a ball volume, an acquisition, a waveform and texts
                    with ismrmrd.ProtocolSerializer, then prints the replies
                    read back with ismrmrd.ProtocolDeserializer as JSON.
  decode FILE       prints, as JSON, the messages of a file written by the
                    Rust codec, as ismrmrd.ProtocolDeserializer reads them.
All socket reads time out after 10 s.
"""
import json
import socket
import sys

import numpy as np
import ismrmrd

# Geometry shared with serve_python.rs.
NX, NY, NZ = 20, 18, 16
FOV = (30.0, 27.0, 32.0)
POSITION = (12.5, -7.25, 40.0)
READ = (0.0, 1.0, 0.0)
PHASE = (-1.0, 0.0, 0.0)
SLICE = (0.0, 0.0, 1.0)


def ball():
    """uint16 ball (z, y, x): voxel (x, y, z) set when (x-9)^2+(y-8)^2+(z-7)^2 <= 36."""
    z, y, x = np.mgrid[0:NZ, 0:NY, 0:NX]
    return (((x - 9) ** 2 + (y - 8) ** 2 + (z - 7) ** 2) <= 36).astype(np.uint16)


def client(host, port):
    sock = socket.create_connection((host, port), timeout=10)
    out = sock.makefile("wb")
    ser = ismrmrd.ProtocolSerializer(out)
    ser.serialize(ismrmrd.ConfigFile("organflow"))
    ser.serialize(ismrmrd.ConfigText('{"parameters": {}}'))
    for i in range(3):
        img = ismrmrd.Image.from_array(ball())
        img.field_of_view[:] = FOV
        img.position[:] = POSITION
        img.read_dir[:] = READ
        img.phase_dir[:] = PHASE
        img.slice_dir[:] = SLICE
        img.acquisition_time_stamp = 1000 + 50 * i
        img.image_index = i
        ser.serialize(img)
        if i == 0:
            data = np.ones((2, 5), dtype=np.complex64)
            ser.serialize(ismrmrd.Acquisition.from_array(data, np.zeros((5, 2), np.float32)))
            ser.serialize(ismrmrd.Waveform.from_array(np.ones((2, 7), dtype=np.uint32)))
            ser.serialize("a log line from python")
    ser.close()  # sends CLOSE and flushes
    replies = []
    des = ismrmrd.ProtocolDeserializer(sock.makefile("rb"))
    for msg in des.deserialize():
        replies.append(msg if isinstance(msg, str) else type(msg).__name__)
    print(json.dumps({"replies": replies, "voxels_set": int(ball().sum())}))


def header_dict(h):
    out = {}
    for name, _ in h._fields_:
        v = getattr(h, name)
        out[name] = list(v) if hasattr(v, "__len__") else v
    return out


def decode(path):
    msgs = []
    with ismrmrd.ProtocolDeserializer(path) as des:
        for msg in des.deserialize():
            if isinstance(msg, ismrmrd.Image):
                msgs.append({
                    "image": header_dict(msg.getHead()),
                    "meta": dict(msg.meta),
                    # data is (channels, z, y, x); ravel = x fastest, as on the wire.
                    "data": [float(v) for v in msg.data.ravel()],
                })
            elif isinstance(msg, ismrmrd.ConfigFile):
                msgs.append({"config_file": str(msg)})
            elif isinstance(msg, str):
                msgs.append({"text": msg})
            else:
                msgs.append({"other": type(msg).__name__})
    print(json.dumps(msgs))


if __name__ == "__main__":
    if sys.argv[1] == "client":
        client(sys.argv[2], int(sys.argv[3]))
    else:
        decode(sys.argv[2])
