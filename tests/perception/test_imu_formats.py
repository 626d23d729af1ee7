"""IMU vendor export readers, each on a small file written here from the vendor's documented layout:
values go in in the vendor's units and on its clock, and must come back in rad/s, m/s^2 and seconds,
named by segment; every bad input is one InputError naming the file and the problem. The Movella DOT and
Xsens MT Manager readers also read real exports (data/imu, data/NOTICE)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from perception.imu_formats import ImuMap, load_imu_map, read_imu_file, read_imu_files, to_segments
from pipeline.core.errors import InputError

RATE_HZ = 60.0
N = 120


def motion(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) gyro rad/s and (N, 3) acc m/s^2 of a swinging leg (gravity included)."""
    rng = np.random.default_rng(seed)
    t = np.arange(N) / RATE_HZ
    gyro = np.column_stack([2.0 * np.sin(2 * np.pi * t), 0.3 * np.cos(2 * np.pi * t), rng.normal(0, 0.05, N)])
    acc = np.column_stack([1.5 * np.sin(2 * np.pi * t), rng.normal(0, 0.2, N), 9.81 + np.cos(2 * np.pi * t)])
    return gyro, acc


def dot_csv(path: Path, gyro: np.ndarray, acc: np.ndarray, t0_us: int = 4_294_000_000, mac="D4:22:CD:00:12:34",
            columns="Acc") -> Path:
    """A Movella DOT export: `Key:,value` lines, then PacketCounter,SampleTimeFine,Euler,Acc,Gyr (deg/s)."""
    lines = [f"DeviceTag:,DOT 3", f"MAC address:,{mac}", "FirmwareVersion:,2.4.0", "SyncStatus:,Synced",
             "OutputRate:,60Hz", "Measurement Mode:,Custom Mode 4", "StartTime:,2024-01-01 10:00:00"]
    acc_names = "Acc_X,Acc_Y,Acc_Z" if columns == "Acc" else "FreeAcc_X,FreeAcc_Y,FreeAcc_Z"
    lines.append(f"PacketCounter,SampleTimeFine,Quat_W,Quat_X,Quat_Y,Quat_Z,{acc_names},Gyr_X,Gyr_Y,Gyr_Z")
    ticks = (t0_us + np.rint(np.arange(N) * 1e6 / RATE_HZ).astype(np.int64)) % 2 ** 32  # wraps past 2^32
    deg = np.rad2deg(gyro)
    for k in range(N):
        lines.append(f"{k},{ticks[k]},1,0,0,0," + ",".join(f"{v:.6f}" for v in (*acc[k], *deg[k])))
    path.write_text("\n".join(lines) + "\n")
    return path


def test_xsens_dot_csv(tmp_path):
    gyro, acc = motion(0)
    path = dot_csv(tmp_path / "DOT_20240101.csv", gyro, acc)
    (stream,) = read_imu_file(path)
    assert "D4:22:CD:00:12:34" in stream.names
    np.testing.assert_allclose(stream.gyro_rad_s, gyro, atol=1e-6)
    np.testing.assert_allclose(stream.acc_m_s2, acc, atol=1e-6)
    dt = np.diff(stream.t_s)  # microseconds -> seconds, unwrapped across the uint32 wrap
    np.testing.assert_allclose(dt, 1 / RATE_HZ, atol=2e-6)
    assert stream.t_s[0] == pytest.approx(4294.0)
    imu_map = ImuMap(sensors={"d422cd001234": "r_shank"})  # another spelling of the MAC
    (out,) = to_segments([stream], imu_map)
    assert out.sensor == "r_shank"


REAL = Path(__file__).resolve().parents[2] / "data" / "imu"


def test_real_movella_dot_export():
    """A DOT offline export as the Movella DOT app wrote it (sep=, first, StartTime, packet 0 empty)."""
    path = REAL / "ydt_D4CA6EF17197_20210830_170505.csv"
    assert path.read_text().startswith("sep=,\nDeviceTag:,ydt\n")
    (stream,) = read_imu_file(path)
    assert stream.names == ("D4CA6EF17197", "ydt", path.stem)  # the MAC from the file name; no StartTime
    assert len(stream.t_s) == 599  # 600 packets, the first (before any measurement) all zero
    np.testing.assert_allclose(np.diff(stream.t_s), 1 / 120, atol=2e-6)
    acc = np.linalg.norm(stream.acc_m_s2, axis=1)
    assert np.all(acc > 5.0) and 9.3 < np.median(acc) < 10.3  # specific force, gravity included
    assert 0.02 < np.median(np.linalg.norm(stream.gyro_rad_s, axis=1)) < 3.0  # deg/s -> rad/s, a moving thigh
    (out,) = to_segments([stream], ImuMap(sensors={"ydt": "r_thigh"}))
    assert out.sensor == "r_thigh" and len(out.t_s) == 599
    (by_mac,) = to_segments([stream], ImuMap(sensors={"D4:CA:6E:F1:71:97": "r_thigh"}))
    np.testing.assert_array_equal(by_mac.gyro_rad_s, out.gyro_rad_s)


def test_real_movella_dot_realtime_export_without_gravity_is_refused():
    path = REAL / "LFemur_20210820_202113_831.csv"
    with pytest.raises(InputError, match=re.escape(f"{path}: only FreeAcc (gravity removed) and no Acc columns")):
        read_imu_file(path)


def test_dot_export_with_only_empty_packets(tmp_path):
    path = dot_csv(tmp_path / "DOT.csv", *(np.zeros((N, 3)),) * 2)
    with pytest.raises(InputError, match="every sample has acceleration and rate all exactly zero"):
        read_imu_file(path)


def test_real_xsens_mt_manager_exports():
    """Two MTw sensors of one MT Manager recording (SampleTimeFine empty: PacketCounter at the header's
    100 Hz), mapped by device ID: one clock, rad/s and m/s^2 as exported."""
    paths = [REAL / f"MT_012005D6_031-000_{device}.txt" for device in ("00B421AF", "00B4227B")]
    streams = [read_imu_file(p)[0] for p in paths]
    assert [s.names[0] for s in streams] == ["00B421AF", "00B4227B"]
    for stream in streams:
        assert len(stream.t_s) == 500 and stream.t_s[0] == pytest.approx(35.83)
        np.testing.assert_allclose(np.diff(stream.t_s), 0.01, atol=1e-9)
        assert 9.3 < np.median(np.linalg.norm(stream.acc_m_s2, axis=1)) < 10.3
        assert 0.005 < np.median(np.linalg.norm(stream.gyro_rad_s, axis=1)) < 3.0
    np.testing.assert_allclose(streams[0].acc_m_s2[0], [3.030769, 5.254238, -7.714005])
    np.testing.assert_allclose(streams[0].gyro_rad_s[0], [0.005991, -0.032133, 0.022713])
    thigh, shank = to_segments(streams, ImuMap(sensors={"00B421AF": "r_shank", "00b4227b": "r_thigh"}))
    assert (thigh.sensor, shank.sensor) == ("r_thigh", "r_shank")
    np.testing.assert_array_equal(thigh.t_s, shank.t_s)


def mt_txt(path: Path, gyro: np.ndarray, acc: np.ndarray, fine: np.ndarray | None, rate_line: bool,
           counter0: int = 65500) -> Path:
    """An MT Manager export as its newer versions write it: '//  DeviceId:' in the header, no update rate
    (unless rate_line), SampleTimeFine given or all 0, a uint16 PacketCounter that wraps."""
    lines = ["// General information: ", "//  MT Manager version: 2022.2.0 ", "// Device information: ",
             "//  DeviceId: 10B426DB", "//  ProductCode: MTW2-3A7G6", "// Coordinate system: ENU"]
    if rate_line:
        lines.insert(1, "// Update Rate: 60.0Hz")
    lines.append("\t".join(["PacketCounter", "SampleTimeFine", "Acc_X", "Acc_Y", "Acc_Z", "Gyr_X", "Gyr_Y", "Gyr_Z"]))
    for k in range(N):
        time = 0 if fine is None else int(fine[k])
        values = [f"{v:.6f}" for v in (*acc[k], *gyro[k])]
        lines.append("\t".join([f"{(counter0 + k) % 2 ** 16:05d}", str(time)] + values))
    path.write_text("\n".join(lines) + "\n")
    return path


def test_xsens_mt_times_from_sample_time_fine_or_the_packet_counter(tmp_path, caplog):
    gyro, acc = motion(1)
    ticks = (4_294_960_000 + np.rint(np.arange(N) * 1e4 / RATE_HZ).astype(np.int64)) % 2 ** 32  # 10 kHz, wraps
    (stream,) = read_imu_file(mt_txt(tmp_path / "fine.txt", gyro, acc, ticks, rate_line=False))
    assert stream.names == ("10B426DB", "fine")
    np.testing.assert_allclose(np.diff(stream.t_s), 1 / RATE_HZ, atol=1e-4)
    np.testing.assert_allclose(stream.gyro_rad_s, gyro, atol=1e-6)
    np.testing.assert_allclose(stream.acc_m_s2, acc, atol=1e-6)
    counted = mt_txt(tmp_path / "MT_01_000_10B426DB.txt", gyro, acc, None, rate_line=False)
    with pytest.raises(InputError, match=re.escape(f"{counted}: SampleTimeFine holds no times and no")):
        read_imu_file(counted)
    (stream,) = read_imu_file(counted, ImuMap(rate_hz=RATE_HZ))  # the counter wraps past 65535
    np.testing.assert_allclose(stream.t_s, (65500 + np.arange(N)) / RATE_HZ)
    rated = mt_txt(tmp_path / "rated.txt", gyro, acc, None, rate_line=True)
    np.testing.assert_allclose(read_imu_file(rated)[0].t_s, (65500 + np.arange(N)) / 60.0)
    with pytest.raises(InputError, match="the header's update rate 60 Hz differs from rate_hz: 100"):
        read_imu_file(rated, ImuMap(rate_hz=100.0))
    lines = counted.read_text().splitlines()
    lines[20] = "\t".join(lines[20].split("\t")[:2] + [""] * 6)  # a packet the station lost
    counted.write_text("\n".join(lines) + "\n")
    (stream,) = read_imu_file(counted, ImuMap(rate_hz=RATE_HZ))
    assert len(stream.t_s) == N - 1 and "1 of 120 rows without Acc or Gyr (packets lost) left out" in caplog.text
    assert not np.any(np.isclose(stream.t_s, (65500 + 13) / RATE_HZ))


def apdm_h5(path: Path, cases: dict[str, tuple[str | None, np.ndarray, np.ndarray]], t0_us: int = 1_700_000_000_000_000,
            gyro_units: str | None = None) -> Path:
    """An APDM Opal v5 file: /Sensors/<case>/Accelerometer, Gyroscope, Time (us), Configuration 'Label 0'."""
    import h5py

    with h5py.File(path, "w") as f:
        f.attrs["FileFormatVersion"] = 5
        f.create_group("Processed")
        for case, (label, gyro, acc) in cases.items():
            g = f.create_group(f"Sensors/{case}")
            g.create_dataset("Accelerometer", data=acc.astype(np.float32))
            gyro_ds = g.create_dataset("Gyroscope", data=gyro.astype(np.float32))
            if gyro_units:
                gyro_ds.attrs["Units"] = gyro_units
            g.create_dataset("Time", data=(t0_us + np.rint(np.arange(len(acc)) * 1e6 / 128).astype(np.uint64)))
            g.create_dataset("Magnetometer", data=np.zeros((len(acc), 3), np.float32))
            config = g.create_group("Configuration")
            if label is not None:
                config.attrs["Label 0"] = np.bytes_(label)
    return path


def test_apdm_opal_h5(tmp_path):
    (g1, a1), (g2, a2) = motion(1), motion(2)
    path = apdm_h5(tmp_path / "walk.h5", {"3142": ("Right Thigh", g1, a1), "SI-000777": (None, g2, a2)})
    streams = read_imu_file(path)
    assert [s.names for s in streams] == [("Right Thigh", "3142"), ("SI-000777",)]
    np.testing.assert_allclose(streams[0].gyro_rad_s, g1, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(streams[1].acc_m_s2, a2, rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(np.diff(streams[0].t_s), 1 / 128, atol=2e-6)
    assert streams[0].t_s[0] == pytest.approx(1.7e9)
    # the label names its segment; the other case is mapped by its id
    out = to_segments(streams, ImuMap(sensors={"SI-000777": "l_shank"}))
    assert [s.sensor for s in out] == ["r_thigh", "l_shank"]
    # a Units attribute wins over the documented default
    path = apdm_h5(tmp_path / "deg.h5", {"9": ("Left Thigh", np.rad2deg(g1), a1)}, gyro_units="deg/s")
    (stream,) = read_imu_file(path)
    np.testing.assert_allclose(stream.gyro_rad_s, g1, rtol=1e-5, atol=1e-5)


def shimmer_csv(path: Path, devices: dict[str, tuple[np.ndarray, np.ndarray]], units_row: bool = True,
                gyro_unit: str = "deg/s", low_noise_too: bool = True) -> Path:
    """A Consensys export: "sep=,", names <device>_Signal_CAL, a CAL row, a units row, samples."""
    names, units, columns = [], [], []
    t_ms = 1.7e12 + np.arange(N) * 1000 / RATE_HZ
    for device, (gyro, acc) in devices.items():
        signals = [("Timestamp_Unix_CAL", "ms", t_ms)]
        if low_noise_too:  # a low-noise accelerometer that clipped: the wide-range one must be used
            signals += [(f"Accel_LN_{a}_CAL", "m/(s^2)", np.clip(acc[:, k], -19.6, 19.6) * 0 + 1.0)
                        for k, a in enumerate("XYZ")]
        signals += [(f"Accel_WR_{a}_CAL", "m/(s^2)", acc[:, k]) for k, a in enumerate("XYZ")]
        signals += [(f"Gyro_{a}_CAL", gyro_unit, np.rad2deg(gyro[:, k])) for k, a in enumerate("XYZ")]
        for signal, unit, values in signals:
            names.append(f"{device}_{signal}")
            units.append(unit)
            columns.append(values)
    lines = ['"sep=,"', ",".join(names), ",".join("CAL" for _ in names)]
    if units_row:
        lines.append(",".join(units))
    values = np.column_stack(columns)
    lines += [",".join(f"{v:.6f}" for v in row) for row in values]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_shimmer_consensys_csv(tmp_path):
    (g1, a1), (g2, a2) = motion(3), motion(4)
    path = shimmer_csv(tmp_path / "session.csv", {"Shimmer_8665": (g1, a1), "Shimmer_D0CD": (g2, a2)})
    streams = read_imu_file(path)
    assert [s.names[0] for s in streams] == ["8665", "D0CD"]
    np.testing.assert_allclose(streams[0].gyro_rad_s, g1, atol=1e-6)
    np.testing.assert_allclose(streams[1].acc_m_s2, a2, atol=1e-6)  # wide range, not the LN column
    np.testing.assert_allclose(np.diff(streams[0].t_s), 1 / RATE_HZ, atol=1e-6)
    out = to_segments(streams, ImuMap(sensors={"Shimmer_8665": "l_thigh", "D0CD": "r_thigh"}))
    assert [s.sensor for s in out] == ["r_thigh", "l_thigh"]
    np.testing.assert_allclose(out[0].acc_m_s2, a2, atol=1e-6)


def test_generic_csv_with_a_map(tmp_path):
    gyro, acc = motion(5)
    rows = ["time_ms;unit;gx;gy;gz;ax;ay;az"]
    for k in range(N):
        for unit, g in (("left", gyro), ("right", -gyro)):
            rows.append(f"{1000 * k / RATE_HZ:.3f};{unit};" + ";".join(f"{v:.6f}" for v in np.rad2deg(g[k]))
                        + ";" + ";".join(f"{v / 9.81:.6f}" for v in acc[k]))
    data = tmp_path / "logger.txt"
    data.write_text("# my logger\n" + "\n".join(rows) + "\n")
    map_yaml = tmp_path / "map.yaml"
    map_yaml.write_text("sensors: {left: l_shank, right: r_shank}\n"
                        "csv:\n  time: {column: time_ms, unit: ms}\n"
                        "  gyro: {columns: [gx, gy, gz], unit: deg/s}\n"
                        "  acc: {columns: [ax, ay, az], unit: g}\n"
                        "  sensor_column: unit\n  delimiter: ';'\n  skip_rows: 1\n")
    out = read_imu_files([data], load_imu_map(map_yaml))
    assert [s.sensor for s in out] == ["r_shank", "l_shank"]
    np.testing.assert_allclose(out[0].gyro_rad_s, -gyro, atol=1e-6)
    np.testing.assert_allclose(out[1].acc_m_s2, acc, atol=1e-5)
    np.testing.assert_allclose(out[1].t_s, np.arange(N) / RATE_HZ, atol=1e-6)


def error_of(call) -> str:
    with pytest.raises(InputError) as info:
        call()
    text = str(info.value)
    assert "\n" not in text
    return text


def test_unknown_files_and_columns(tmp_path):
    gyro, acc = motion(6)
    other = tmp_path / "other.csv"
    other.write_text("stamp,wx,wy,wz\n1,2,3,4\n")
    assert re.search(r"other\.csv: not an IMU export .*first line: 'stamp, wx, wy, wz'.*csv: in --imu-map",
                     error_of(lambda: read_imu_file(other)))
    free = dot_csv(tmp_path / "free.csv", gyro, acc, columns="FreeAcc")
    assert "free.csv: only FreeAcc" in error_of(lambda: read_imu_file(free))
    no_gyro = tmp_path / "nogyro.csv"
    no_gyro.write_text(dot_csv(tmp_path / "x.csv", gyro, acc).read_text().replace("Gyr_", "Rot_"))
    assert re.search(r"nogyro\.csv: no Gyr_X, Gyr_Y, Gyr_Z columns \(angular rate in deg/s\); columns found: "
                     r"PacketCounter, SampleTimeFine", error_of(lambda: read_imu_file(no_gyro)))
    units = shimmer_csv(tmp_path / "units.csv", {"Shimmer_1": (gyro, acc)}, gyro_unit="rpm")
    assert "units.csv: Shimmer_1_Gyro_X_CAL: units 'rpm'; expected deg/s" in error_of(lambda: read_imu_file(units))
    grams = apdm_h5(tmp_path / "g.h5", {"7": ("Right Shank", gyro, acc / 9.81)})
    assert re.search(r"g\.h5: device Right Shank \(r_shank\): acc magnitude median 1\.\d\d looks like g units",
                     error_of(lambda: read_imu_files([grams], ImuMap())))
    empty = tmp_path / "empty.h5"
    apdm_h5(empty, {})
    assert "empty.h5: no /Sensors group" in error_of(lambda: read_imu_file(empty))


def test_unmapped_sensor_twice_mapped_and_clocks(tmp_path):
    gyro, acc = motion(7)
    dot = read_imu_file(dot_csv(tmp_path / "a.csv", gyro, acc))
    text = error_of(lambda: to_segments(dot, ImuMap()))
    assert re.search(r"a\.csv: device 'D4:22:CD:00:12:34', 'DOT 3', 'a' is mapped to no segment; add one of its "
                     r"names under sensors: in --imu-map MAP.yaml", text)
    other = read_imu_file(dot_csv(tmp_path / "b.csv", gyro, acc, mac="D4:22:CD:00:99:99"))
    both = ImuMap(sensors={"D4:22:CD:00:12:34": "r_thigh", "D4:22:CD:00:99:99": "r_thigh"})
    assert "are both r_thigh" in error_of(lambda: to_segments([*dot, *other], both))
    # a device on another clock (a Shimmer's Unix time beside a DOT's power-on counter)
    shimmer = read_imu_file(shimmer_csv(tmp_path / "s.csv", {"Shimmer_1": (gyro, acc)}))
    mixed = ImuMap(sensors={"D4:22:CD:00:12:34": "r_thigh", "1": "l_thigh"})
    assert re.search(r"a\.csv: the IMU clocks cannot be aligned: the sensors' sample times do not overlap "
                     r"\(r_thigh \(a\.csv D4:22:CD:00:12:34\) 4294\.000-", error_of(lambda: to_segments([*dot, *shimmer], mixed)))
    # left out on purpose
    skipped = to_segments([*dot, *shimmer], ImuMap(sensors={"D4:22:CD:00:12:34": "r_thigh", "1": "none"}))
    assert [s.sensor for s in skipped] == ["r_thigh"]


@pytest.mark.parametrize("text, message", [
    ("sensors: {a: r_knee}\n", "sensors.a: 'r_knee'; expected one of r_thigh, r_shank, l_thigh, l_shank or none"),
    ("sensors: {a: r_thigh, b: r_thigh}\n", "sensors: r_thigh given to more than one device"),
    ("sensor: {a: r_thigh}\n", "unknown keys sensor; valid: sensors, csv, clock_offset_s, rate_hz"),
    ("sensors: {}\nclock_offset_s: soon\n", "clock_offset_s: expected seconds, found 'soon'"),
    ("sensors: {}\nrate_hz: -100\n", "rate_hz: expected a sample rate in Hz, found -100"),
    ("csv: {time: {column: t, unit: min}, gyro: {columns: [a, b, c], unit: rad/s}, acc: {columns: [d, e, f], "
     "unit: g}}\n", "csv.time.unit: 'min'; expected one of s, ms, us, ns"),
])
def test_bad_map(tmp_path, text, message):
    path = tmp_path / "map.yaml"
    path.write_text(text)
    assert error_of(lambda: load_imu_map(path)) == f"{path}: {message}"
