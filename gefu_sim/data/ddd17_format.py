"""DDD17/DDD20 raw recording format, byte for byte (ddd20-utils record.py / caer.py).

Pure encoders and decoders of single cAER packets; the reader and writer build on them.

/dvs/data        (N, 3) vlen uint8 rows: [ASCII decimal host µs, 28-byte header, payload]
/dvs/timestamp   (N,) int64 host µs
/<signal>/data   (M, 2) float64 [host µs, value];  /<signal>/timestamp (M,) int64
Tables are chunked by 128 rows, grown by 2048, and zero/empty padded at the end.
"""

from __future__ import annotations

import struct

import numpy as np

DVS_SHAPE = (260, 346)  # (H, W) of the DAVIS346
HEADER = struct.Struct("<hhiiiiii")  # etype, esource, esize, eoffset, eoverflow, ecapacity, enumber, evalid
HEADER_SIZE = HEADER.size  # 28
CHUNK_ROWS = 128
BLOCK_ROWS = 2048

SPECIAL, POLARITY, FRAME, IMU6, IMU9 = 0, 1, 2, 3, 4
FRAME_HEAD_WORDS = 9  # info, ts_startframe, ts_endframe, ts_startexposure, ts_endexposure, lenX, lenY, posX, posY
FRAME_ESIZE = 4 * FRAME_HEAD_WORDS + 2 * DVS_SHAPE[0] * DVS_SHAPE[1]  # 179,956
IMU6_ESIZE = 36
DEVICE_WRAP_US = 1 << 31  # the camera's 32-bit signed µs counter wraps every ~35.8 min
SPECIAL_TIMESTAMP_WRAP = 0

# record.py's 21 OpenXC signals (all are written; export.py opens 17 of them).
SIGNALS = (
    "accelerator_pedal_position", "brake_pedal_status", "engine_speed", "fine_odometer_since_restart",
    "fuel_consumed_since_restart", "fuel_level", "headlamp_status", "high_beam_status", "ignition_status",
    "lateral_acceleration", "latitude", "longitude", "longitudinal_acceleration", "odometer",
    "parking_brake_status", "steering_wheel_angle", "torque_at_transmission", "transmission_gear_position",
    "gear_lever_position", "vehicle_speed", "windshield_wiper_status",
)
# export.py's signal columns (the 21 minus four)
EXPORT_SIGNALS = tuple(s for s in SIGNALS if s not in (
    "fine_odometer_since_restart", "lateral_acceleration", "longitudinal_acceleration", "gear_lever_position"))


def header_bytes(etype: int, esize: int, eoffset: int, n: int) -> bytes:
    return HEADER.pack(etype, 1, esize, eoffset, 0, n, n, n)


def host_bytes(host_us: int) -> np.ndarray:
    """Column 0 of a dvs row: the host µs timestamp as ASCII decimal digits."""
    return np.frombuffer(str(int(host_us)).encode("ascii"), dtype=np.uint8)


def encode_polarity(x: np.ndarray, y: np.ndarray, t_device_us: np.ndarray, p: np.ndarray) -> tuple[bytes, bytes]:
    """(header, payload) of a polarity packet. t_device_us: already wrapped to 31 bits."""
    data = (x.astype(np.uint32) << 17) | (y.astype(np.uint32) << 2) | (p.astype(np.uint32) << 1) | np.uint32(1)
    payload = np.empty((len(x), 2), dtype="<u4")
    payload[:, 0] = data
    payload[:, 1] = t_device_us
    return header_bytes(POLARITY, 8, 4, len(x)), payload.tobytes()


def decode_polarity(payload: np.ndarray, capacity: int):
    """(x, y, t_device_us uint32, p bool) of a polarity payload; readers reshape by capacity."""
    words = np.frombuffer(payload, dtype="<u4", count=2 * capacity).reshape(capacity, 2)
    data, ts = words[:, 0], words[:, 1]
    return (data >> 17) & 0x7FFF, (data >> 2) & 0x7FFF, ts, ((data >> 1) & 1).astype(bool)


def encode_frame(image_u8: np.ndarray, t_end_us: int, exposure_us: int) -> tuple[bytes, bytes]:
    """(header, payload) of a frame packet; times are device µs, wrapped here to 31 bits.
    The frame is read out as it ends its exposure, so start-of-frame = start of exposure."""
    if image_u8.shape != DVS_SHAPE or image_u8.dtype != np.uint8:
        raise ValueError(f"APS frames must be uint8 {DVS_SHAPE}, got {image_u8.dtype} {image_u8.shape}")
    start, end = (t_end_us - exposure_us) % DEVICE_WRAP_US, t_end_us % DEVICE_WRAP_US
    head = np.array([1, start, end, start, end, DVS_SHAPE[1], DVS_SHAPE[0], 0, 0], "<u4")
    pixels = (image_u8.astype("<u2") << 8).tobytes()  # normalised to 16 bits, as libcaer
    return header_bytes(FRAME, FRAME_ESIZE, 12, 1), head.tobytes() + pixels


def decode_frame(payload: np.ndarray) -> tuple[int, np.ndarray]:
    """(end-of-frame device µs, uint8 H×W) of a frame payload (viewers use px/256); a frame of
    another size than the DAVIS346's is a ValueError."""
    head = np.frombuffer(payload, dtype="<u4", count=FRAME_HEAD_WORDS)
    if (int(head[5]), int(head[6])) != (DVS_SHAPE[1], DVS_SHAPE[0]):
        raise ValueError(f"a {int(head[5])}×{int(head[6])} frame, not the DAVIS346's {DVS_SHAPE[1]}×{DVS_SHAPE[0]}")
    pixels = np.frombuffer(payload, dtype="<u2", offset=4 * FRAME_HEAD_WORDS, count=DVS_SHAPE[0] * DVS_SHAPE[1])
    return int(head[2]), (pixels >> 8).astype(np.uint8).reshape(DVS_SHAPE)


def encode_special(t_device_us: int, kind: int) -> tuple[bytes, bytes]:
    payload = np.array([(kind << 1) | 1, t_device_us], dtype="<u4")
    return header_bytes(SPECIAL, 8, 4, 1), payload.tobytes()


def encode_imu6(t_device_us: int) -> tuple[bytes, bytes]:
    payload = np.zeros(9, dtype="<u4")
    payload[1] = t_device_us
    return header_bytes(IMU6, IMU6_ESIZE, 4, 1), payload.tobytes()
