"""IMU vendor export files -> the recording's leg IMU streams (DESIGN.md "The recording": imu.csv).

    read_imu_file(path, imu_map)   one vendor file -> VendorStream per device in it, on the vendor's clock
    load_imu_map(path)             the map YAML: device name/serial -> segment, and the generic CSV layout
    to_segments(streams, imu_map)  VendorStreams -> records.ImuStream named r_thigh | r_shank | l_thigh |
                                   l_shank, in rad/s and m/s^2, all on one clock (checked)

Formats, each as its vendor documents it:

- Movella (Xsens) DOT CSV export: "Movella DOT User Manual" (XD0502P, section "Data export") and the
  "Movella DOT Data Export" CSV description: header lines `Key:,value` (DeviceTag, firmware, sync status,
  OutputRate, ...) before the column row `PacketCounter,SampleTimeFine,...`; SampleTimeFine in
  microseconds (uint32, wraps at 2^32); Acc_X..Z m/s^2 with gravity; Gyr_X..Z deg/s; Euler_*, Quat_*,
  FreeAcc_* (gravity removed) and Mag_* are not used. The device's MAC address is in the header or the
  file name.
- Xsens MT Manager text export (MTw Awinda, MTi; the "MT Manager User Manual" on exporting ASCII data, and
  the "MT Low Level Communication Protocol" for SampleTimeFine and PacketCounter): header lines starting
  `//` (`// Update Rate: 100.0Hz` in older versions, `//  DeviceId: 00B4A3CC` in newer ones), then a
  tab-separated column row `PacketCounter<TAB>SampleTimeFine...`; Acc_X..Z m/s^2 with gravity, Gyr_X..Z
  rad/s; SampleTimeFine in ticks of a 10 kHz clock (uint32), often empty or 0, when the times come from
  PacketCounter (uint16, wraps at 2^16; the Awinda station counts for all its sensors) and the update
  rate (the header's, else the map's rate_hz). The device ID (8 hex digits) is in the header or ends the
  file name, MT_<station>_<trial>_<device ID>.txt. Rows without Acc or Gyr (packets the station lost)
  are left out.
- APDM Opal HDF5, file format version 5 ("APDM HDF5 File Format", APDM Wearable Technologies):
  /Sensors/<case id>/Accelerometer (N, 3) m/s^2, Gyroscope (N, 3) rad/s, Time (N,) microseconds since the
  Unix epoch, Configuration with attribute "Label 0" (the placement label the user gave); a dataset's
  "Units" attribute, where present, overrides those units.
- Shimmer Consensys CSV export ("Consensys User Manual", Shimmer): a `sep=,` line (or sep=TAB), a row of
  signal names `<device>_Timestamp_Unix_CAL`, `<device>_Accel_WR_X_CAL` (wide range; `_Accel_LN_` low
  noise is used where WR is absent), `<device>_Gyro_X_CAL`, then a row of CAL/RAW and a row of units (ms,
  m/(s^2), deg/s); one file may hold several devices, each with its own prefix.
- Any other CSV: the map YAML's `csv:` section names the time, gyro and acc columns and their units
  (time s|ms|us|ns, gyro rad/s|deg/s, acc m/s^2|g).

Nothing of a file's metadata is kept but the device's name, label or serial, to match the map; no
vendor field that could name a person (a subject, a session note) is read. Every problem is one
InputError naming the file.
"""

from __future__ import annotations

import csv
import io
import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.core.errors import InputError, load_yaml, quote, regular_file
from pipeline.core.records import GRAVITY_M_S2, IMU_SENSORS, ImuStream, imu_units_problem

log = logging.getLogger(__name__)

FORMATS = ("xsens_dot", "xsens_mt", "apdm_h5", "shimmer_csv", "csv")
TIME_UNITS_S = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
GYRO_UNITS_RAD_S = {"rad/s": 1.0, "deg/s": np.pi / 180.0}
ACC_UNITS_M_S2 = {"m/s^2": 1.0, "g": GRAVITY_M_S2}
SKIP = "none"
"""A map entry `device: none` leaves that device out (a sensor on another body part)."""
MAX_CSV_BYTES = 2_000_000_000
DOT_TIME_WRAP = 2 ** 32
"""SampleTimeFine is a uint32 microsecond counter."""
MT_TICK_S = 1e-4
"""An MT Manager export's SampleTimeFine counts a 10 kHz clock (uint32, wraps like the DOT's)."""
MT_COUNTER_WRAP = 2 ** 16
"""PacketCounter is a uint16."""
SEGMENT_ALIASES = {
    "r_thigh": ("right thigh", "right upper leg", "r thigh", "rthigh"),
    "r_shank": ("right shank", "right shin", "right lower leg", "right tibia", "r shank", "rshank"),
    "l_thigh": ("left thigh", "left upper leg", "l thigh", "lthigh"),
    "l_shank": ("left shank", "left shin", "left lower leg", "left tibia", "l shank", "lshank"),
}
"""Device labels that name a segment without a map (APDM's "Label 0", a DOT tag, a generic sensor name)."""
_MAC = re.compile(r"(?<![0-9A-Fa-f])([0-9A-Fa-f]{2}([:_-]?)(?:[0-9A-Fa-f]{2}\2){4}[0-9A-Fa-f]{2})(?![0-9A-Fa-f])")
"""Six hex pairs with one separator throughout (or none): a MAC address, not a date and time
(2021-08-30_17:05 of a DOT export's StartTime line)."""


@dataclass(frozen=True)
class VendorStream:
    """One device's samples as read from its file: seconds on the vendor's clock, rad/s, m/s^2."""

    source: Path
    names: tuple[str, ...]
    """How the file identifies the device (label, serial, MAC), first the one messages show."""
    t_s: np.ndarray
    gyro_rad_s: np.ndarray
    acc_m_s2: np.ndarray


@dataclass(frozen=True)
class CsvLayout:
    """Columns and units of a CSV in no vendor format (the map YAML's `csv:` section)."""

    time: str
    time_unit: str
    gyro: tuple[str, str, str]
    gyro_unit: str
    acc: tuple[str, str, str]
    acc_unit: str
    sensor: str | None = None
    """Column naming each row's device; None: the whole file is one device, named by the file's stem."""
    delimiter: str = ","
    skip_rows: int = 0
    """Lines before the column row."""


@dataclass(frozen=True)
class ImuMap:
    """The map YAML: which device is which segment, and how to read a generic CSV."""

    path: Path | None = None
    sensors: dict[str, str] = field(default_factory=dict)
    """Device name, label or serial (as the file has it) -> segment, or 'none' to leave it out."""
    csv: CsvLayout | None = None
    clock_offset_s: float | None = None
    """t_camera = t_imu + clock_offset_s where known; None: estimated by cross-correlation in the run."""
    rate_hz: float | None = None
    """The sample rate of an Xsens MT Manager export whose header gives none and whose SampleTimeFine is
    empty (its times are then PacketCounter / rate_hz)."""


def _key(name: str) -> str:
    """A device name as compared: lower case, without separators (D4:22:CD... matches d422cd...)."""
    return re.sub(r"[\s:_\-]", "", str(name)).lower()


# --------------------------------------------------------------------------------------------------
# the map YAML


def _map_error(path: Path, where: str, problem: str) -> InputError:
    return InputError(path, f"{where}: {problem}")


def _layout(path: Path, data) -> CsvLayout:
    if not isinstance(data, dict):
        raise _map_error(path, "csv", f"expected a mapping (time, gyro, acc), found {quote(data)}")
    valid = {"time", "gyro", "acc", "sensor_column", "delimiter", "skip_rows"}
    unknown = sorted(set(map(str, data)) - valid)
    if unknown or not {"time", "gyro", "acc"} <= set(data):
        raise _map_error(path, "csv", f"keys {', '.join(sorted(map(str, data)))}; expected time, gyro, acc "
                                      f"(and optional sensor_column, delimiter, skip_rows)")

    def part(name: str, units: dict, n: int):
        entry = data[name]
        key = "column" if n == 1 else "columns"
        if not isinstance(entry, dict) or set(entry) != {key, "unit"}:
            raise _map_error(path, f"csv.{name}", f"expected {{{key}: ..., unit: ...}}, found {quote(entry)}")
        columns = entry[key]
        columns = [columns] if n == 1 else columns
        if not isinstance(columns, list) or len(columns) != n or not all(isinstance(c, str) for c in columns):
            raise _map_error(path, f"csv.{name}.{key}", f"expected {n} column name{'s' * (n > 1)}, found "
                                                        f"{quote(entry[key])}")
        if entry["unit"] not in units:
            raise _map_error(path, f"csv.{name}.unit", f"{quote(entry['unit'])}; expected one of "
                                                       f"{', '.join(units)}")
        return tuple(columns), entry["unit"]

    (time,), time_unit = part("time", TIME_UNITS_S, 1)
    gyro, gyro_unit = part("gyro", GYRO_UNITS_RAD_S, 3)
    acc, acc_unit = part("acc", ACC_UNITS_M_S2, 3)
    delimiter = data.get("delimiter", ",")
    delimiter = "\t" if delimiter in ("\\t", "tab") else delimiter
    if not isinstance(delimiter, str) or len(delimiter) != 1:
        raise _map_error(path, "csv.delimiter", f"expected one character, found {quote(delimiter)}")
    skip = data.get("skip_rows", 0)
    if isinstance(skip, bool) or not isinstance(skip, int) or not 0 <= skip <= 1000:
        raise _map_error(path, "csv.skip_rows", f"expected a whole number 0-1000, found {quote(skip)}")
    sensor = data.get("sensor_column")
    if sensor is not None and not isinstance(sensor, str):
        raise _map_error(path, "csv.sensor_column", f"expected a column name, found {quote(sensor)}")
    return CsvLayout(time, time_unit, gyro, gyro_unit, acc, acc_unit, sensor, delimiter, skip)


def load_imu_map(path: str | Path | None) -> ImuMap:
    """Read the map YAML (None: no map, devices are matched by their labels alone).

        sensors: {D4:22:CD:00:12:34: r_thigh, "3142": r_shank, lumbar: none}
        csv: {time: {column: t_ms, unit: ms}, gyro: {columns: [gx, gy, gz], unit: deg/s},
              acc: {columns: [ax, ay, az], unit: g}, sensor_column: device}
        clock_offset_s: 0.0      # optional: t_camera = t_imu + offset; absent: estimated in the run
        rate_hz: 100             # optional: an Xsens MT Manager export's rate, where its header has none

    Quote a serial that YAML would read as a number (all digits and colons)."""
    if path is None:
        return ImuMap()
    path = Path(path)
    data = load_yaml(path, InputError, "IMU map not found")
    if not isinstance(data, dict) or not data:
        raise InputError(path, f"expected a mapping with 'sensors' (and optional csv, clock_offset_s), found "
                               f"{quote(data)}")
    unknown = sorted(set(map(str, data)) - {"sensors", "csv", "clock_offset_s", "rate_hz"})
    if unknown:
        raise InputError(path, f"unknown keys {', '.join(unknown)}; valid: sensors, csv, clock_offset_s, rate_hz")
    sensors = data.get("sensors") or {}
    if not isinstance(sensors, dict):
        raise _map_error(path, "sensors", f"expected a mapping device -> segment, found {quote(sensors)}")
    mapping: dict[str, str] = {}
    for name, segment in sensors.items():
        if segment is None or str(segment) not in (*IMU_SENSORS, SKIP):
            raise _map_error(path, f"sensors.{name}", f"{quote(segment)}; expected one of "
                                                      f"{', '.join(IMU_SENSORS)} or {SKIP}")
        if _key(name) in {_key(k) for k in mapping}:
            raise _map_error(path, f"sensors.{name}", "listed twice")
        mapping[str(name)] = str(segment)
    taken = [s for s in mapping.values() if s != SKIP]
    twice = sorted({s for s in taken if taken.count(s) > 1})
    if twice:
        raise _map_error(path, "sensors", f"{', '.join(twice)} given to more than one device")
    offset = data.get("clock_offset_s")
    if offset is not None and (isinstance(offset, bool) or not isinstance(offset, (int, float))
                               or not np.isfinite(offset)):
        raise _map_error(path, "clock_offset_s", f"expected seconds, found {quote(offset)}")
    rate = data.get("rate_hz")
    if rate is not None and (isinstance(rate, bool) or not isinstance(rate, (int, float)) or not 0 < rate < 1e5):
        raise _map_error(path, "rate_hz", f"expected a sample rate in Hz, found {quote(rate)}")
    layout = None if data.get("csv") is None else _layout(path, data["csv"])
    return ImuMap(path=path, sensors=mapping, csv=layout,
                  clock_offset_s=None if offset is None else float(offset),
                  rate_hz=None if rate is None else float(rate))


# --------------------------------------------------------------------------------------------------
# reading the files


def _text_lines(path: Path, n: int = 64) -> list[str]:
    """The first n lines of a text file ([] for a binary one)."""
    with open(path, "rb") as f:
        head = f.read(65536)
    if b"\x00" in head:
        return []
    return head.decode("utf-8-sig", errors="replace").splitlines()[:n]


def detect_format(path: Path, imu_map: ImuMap) -> str:
    """Which of FORMATS `path` is, from its content; one error listing what was found otherwise."""
    with open(path, "rb") as f:
        magic = f.read(8)
    if magic == b"\x89HDF\r\n\x1a\n":
        return "apdm_h5"
    lines = _text_lines(path)
    if any(line.split(",")[0].strip() == "PacketCounter" for line in lines):
        return "xsens_dot"  # (a DOT export starts with a sep=, line too)
    if any(line.split("\t")[0].strip() == "PacketCounter" for line in lines):
        return "xsens_mt"
    if lines and lines[0].strip().strip('"').lower().startswith("sep="):
        return "shimmer_csv"
    if imu_map.csv is not None:
        return "csv"
    first = next((line for line in lines if line.strip()), "")
    found = ", ".join(c.strip() for c in re.split(r"[,;\t]", first)[:12]) if first else "no text"
    raise InputError(path, f"not an IMU export koopgait knows (Movella DOT CSV, Xsens MT Manager .txt, APDM "
                           f"Opal .h5, Shimmer Consensys CSV); first line: {quote(found)}; describe its columns "
                           f"and units under csv: in --imu-map")


def _finite_rows(path: Path, what: str, values: np.ndarray, first_row: int) -> None:
    bad = ~np.isfinite(values).all(axis=1)
    if bad.any():
        raise InputError(path, f"{what}: row {first_row + int(np.argmax(bad))} has an empty or non-numeric value")


def _increasing(path: Path, name: str, t_s: np.ndarray, first_row: int = 0) -> None:
    if len(t_s) < 2:
        raise InputError(path, f"{name}: {len(t_s)} sample; expected a stream of IMU samples")
    step = np.diff(t_s)
    if np.any(step <= 0):
        k = int(np.argmax(step <= 0)) + 1
        raise InputError(path, f"{name}: sample {first_row + k} at {t_s[k]:.6f} s is not after the one before "
                               f"({t_s[k - 1]:.6f} s); expected strictly increasing times")


def _numbers(path: Path, rows: list[list[str]], columns: list[int], what: str, first_row: int) -> np.ndarray:
    out = np.full((len(rows), len(columns)), np.nan)
    for i, row in enumerate(rows):
        for j, c in enumerate(columns):
            cell = row[c].strip() if c < len(row) else ""
            try:
                out[i, j] = float(cell) if cell else np.nan
            except ValueError:
                raise InputError(path, f"{what}: row {first_row + i} has {quote(cell)}, not a number") from None
    return out


def _read_csv(path: Path, skip: int, delimiter: str = ",") -> tuple[list[str], list[list[str]]]:
    if regular_file(path, InputError, "IMU file not found") > MAX_CSV_BYTES:
        raise InputError(path, f"bigger than {MAX_CSV_BYTES / 1e9:g} GB; expected one IMU export")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputError(path, f"not UTF-8 text (byte at offset {exc.start}); expected a CSV export") from None
    rows = [r for r in csv.reader(io.StringIO(text), delimiter=delimiter)]
    if len(rows) <= skip:
        raise InputError(path, f"{len(rows)} lines; expected a column row after {skip} header lines")
    header = [c.strip() for c in rows[skip]]
    data = [r for r in rows[skip + 1:] if any(c.strip() for c in r)]
    if not data:
        raise InputError(path, "no samples after the column row")
    return header, data


def _need(path: Path, header: list[str], names: list[str], what: str) -> list[int]:
    missing = [n for n in names if n not in header]
    if missing:
        raise InputError(path, f"no {', '.join(missing)} column{'s' * (len(missing) > 1)} ({what}); columns "
                               f"found: {', '.join(header[:24])}{', ...' if len(header) > 24 else ''}")
    return [header.index(n) for n in names]


def read_xsens_dot(path: Path) -> tuple[VendorStream, ...]:
    """A Movella DOT CSV export: one device per file (see the module docstring for the format)."""
    lines = _text_lines(path)
    skip = next((i for i, line in enumerate(lines) if line.split(",")[0].strip() == "PacketCounter"), None)
    if skip is None:
        raise InputError(path, "no PacketCounter column row; expected a Movella DOT CSV export")
    header, rows = _read_csv(path, skip)
    if "SampleTimeFine" not in header:
        raise InputError(path, f"no SampleTimeFine column (microseconds); columns found: {', '.join(header)}")
    if "Acc_X" not in header and "FreeAcc_X" in header:
        raise InputError(path, f"only FreeAcc (gravity removed) and no Acc columns; columns found: "
                               f"{', '.join(header)}; export with a mode that records acceleration with "
                               f"gravity (Acc_X..Z, e.g. Custom Mode 4 or 5)")
    t_col = _need(path, header, ["SampleTimeFine"], "SampleTimeFine in microseconds")
    acc_col = _need(path, header, ["Acc_X", "Acc_Y", "Acc_Z"], "acceleration in m/s^2")
    gyro_col = _need(path, header, ["Gyr_X", "Gyr_Y", "Gyr_Z"], "angular rate in deg/s")
    first = skip + 2
    ticks = _numbers(path, rows, t_col, "SampleTimeFine", first)[:, 0]
    acc = _numbers(path, rows, acc_col, "Acc", first)
    gyro = _numbers(path, rows, gyro_col, "Gyr", first)
    _finite_rows(path, "SampleTimeFine, Acc and Gyr", np.column_stack([ticks, acc, gyro]), first)
    # the DOT writes its first packet before the first measurement: acceleration and rate all exactly zero
    empty = np.all(acc == 0.0, axis=1) & np.all(gyro == 0.0, axis=1)
    lead = len(empty) if empty.all() else int(np.argmax(~empty))
    if lead == len(empty):
        raise InputError(path, "every sample has acceleration and rate all exactly zero")
    if lead:
        log.info("%s: the first %d sample(s), acceleration and rate all exactly zero, left out", path, lead)
        ticks, acc, gyro, first = ticks[lead:], acc[lead:], gyro[lead:], first + lead
    t_s = _unwrapped(ticks, DOT_TIME_WRAP) * 1e-6
    macs, tags = [], []
    for line in lines[:skip]:
        key, _, value = line.partition(",")
        if key.strip().rstrip(":").lower() in ("devicetag", "device tag", "tag"):
            tags.append(value.strip().strip(","))
        macs += [m.group(1) for m in _MAC.finditer(line)]
    macs += [m.group(1) for m in _MAC.finditer(path.stem)]
    names = [n for n in dict.fromkeys([*macs, *tags, path.stem]) if n]
    _increasing(path, names[0], t_s, first)
    return (VendorStream(path, tuple(names), t_s, gyro * GYRO_UNITS_RAD_S["deg/s"], acc),)


def _unwrapped(counter: np.ndarray, wrap: int) -> np.ndarray:
    """A counter that wraps at `wrap`, unwrapped (a step back by more than half the range is one wrap)."""
    return counter + wrap * np.concatenate([[0], np.cumsum(np.diff(counter) < -wrap / 2)])


def read_xsens_mt(path: Path, rate_hz: float | None = None) -> tuple[VendorStream, ...]:
    """An Xsens MT Manager text export: one device per file (see the module docstring for the format).
    rate_hz: the sample rate where the header gives none and SampleTimeFine holds no times."""
    lines = _text_lines(path)
    skip = next((i for i, line in enumerate(lines) if line.split("\t")[0].strip() == "PacketCounter"), None)
    if skip is None:
        raise InputError(path, "no PacketCounter column row; expected an Xsens MT Manager export")
    header, rows = _read_csv(path, skip, "\t")
    acc_col = _need(path, header, ["Acc_X", "Acc_Y", "Acc_Z"], "acceleration in m/s^2")
    gyro_col = _need(path, header, ["Gyr_X", "Gyr_Y", "Gyr_Z"], "angular rate in rad/s")
    first = skip + 2
    acc = _numbers(path, rows, acc_col, "Acc", first)
    gyro = _numbers(path, rows, gyro_col, "Gyr", first)
    counter = _numbers(path, rows, [0], "PacketCounter", first)[:, 0]
    fine = (_numbers(path, rows, [header.index("SampleTimeFine")], "SampleTimeFine", first)[:, 0]
            if "SampleTimeFine" in header else np.full(len(rows), np.nan))
    kept = np.isfinite(acc).all(axis=1) & np.isfinite(gyro).all(axis=1)
    if not kept.any():
        raise InputError(path, "no row has all of Acc_X..Z and Gyr_X..Z; export the calibrated acceleration "
                               "and angular rate")
    if not kept.all():
        log.warning("%s: %d of %d rows without Acc or Gyr (packets lost) left out", path, int((~kept).sum()), len(kept))
    fine = _unwrapped(fine[kept], DOT_TIME_WRAP)
    if np.isfinite(fine).all() and np.all(np.diff(fine) > 0):
        t_s = fine * MT_TICK_S
    else:  # SampleTimeFine empty (or all 0, as newer MT Manager versions write it): the packet counter
        header_rate = next((float(m.group(1)) for line in lines[:skip]
                            if (m := re.match(r"//\s*Update Rate:\s*([0-9.]+)\s*Hz", line.strip(), re.I))), None)
        rate = header_rate or rate_hz
        if not rate:
            raise InputError(path, "SampleTimeFine holds no times and no '// Update Rate: ...Hz' line gives the "
                                   "rate; give the rate as rate_hz: in --imu-map, or export with SampleTimeFine")
        if header_rate and rate_hz and abs(header_rate - rate_hz) > 1e-6 * rate_hz:
            raise InputError(path, f"the header's update rate {header_rate:g} Hz differs from rate_hz: {rate_hz:g} "
                                   f"of the IMU map")
        _finite_rows(path, "PacketCounter", counter[:, None], first)
        t_s = _unwrapped(counter[kept], MT_COUNTER_WRAP) / rate
    ids = [m.group(1) for line in lines[:skip] if (m := re.match(r"//\s*DeviceId:\s*([0-9A-Fa-f]{8})\b", line.strip()))]
    device = re.search(r"_([0-9A-Fa-f]{8})$", path.stem)
    names = tuple(dict.fromkeys(n for n in (*ids, device.group(1) if device else None, path.stem) if n))
    _increasing(path, names[0], t_s, first)
    return (VendorStream(path, names, t_s, gyro[kept], acc[kept]),)


def _h5_units(path: Path, dataset, name: str, units: dict, default: str) -> float:
    unit = dataset.attrs.get("Units", default)
    unit = unit.decode() if isinstance(unit, bytes) else str(unit)
    spelled = {"m/s^2": ("m/s^2", "m/s2", "m/(s^2)"), "rad/s": ("rad/s",), "deg/s": ("deg/s", "dps"), "g": ("g",),
               "s": ("s",), "ms": ("ms",), "us": ("us", "µs", "microseconds")}
    for canonical, forms in spelled.items():
        if unit.strip().lower() in forms and canonical in units:
            return units[canonical]
    raise InputError(path, f"{name}: units {quote(unit)}; expected one of {', '.join(units)}")


def read_apdm_h5(path: Path) -> tuple[VendorStream, ...]:
    """An APDM Opal HDF5 file (format version 5): one VendorStream per case under /Sensors."""
    try:
        import h5py
    except ImportError:  # setup.cfg installs it; a trimmed environment may not have it
        raise InputError(path, "reading APDM .h5 needs h5py (pip install h5py)") from None
    try:
        with h5py.File(path, "r") as f:
            if "Sensors" not in f or not isinstance(f["Sensors"], h5py.Group) or not len(f["Sensors"]):
                raise InputError(path, f"no /Sensors group with devices (groups found: "
                                       f"{', '.join(f.keys()) or 'none'}); expected an APDM Opal v5 .h5 file")
            streams = []
            for case in sorted(f["Sensors"]):
                group = f["Sensors"][case]
                where = f"/Sensors/{case}"
                found = sorted(group.keys())
                missing = [k for k in ("Accelerometer", "Gyroscope", "Time") if k not in group]
                if missing:
                    raise InputError(path, f"{where}: no {', '.join(missing)}; found {', '.join(found)}")
                acc, gyro, time = group["Accelerometer"], group["Gyroscope"], group["Time"]
                n = time.shape[0] if time.ndim == 1 else -1
                if acc.shape != (n, 3) or gyro.shape != (n, 3):
                    raise InputError(path, f"{where}: Accelerometer {acc.shape}, Gyroscope {gyro.shape}, Time "
                                           f"{time.shape}; expected (N, 3), (N, 3), (N,)")
                acc_m_s2 = np.asarray(acc, float) * _h5_units(path, acc, f"{where}/Accelerometer",
                                                              ACC_UNITS_M_S2, "m/s^2")
                gyro_rad_s = np.asarray(gyro, float) * _h5_units(path, gyro, f"{where}/Gyroscope",
                                                                 GYRO_UNITS_RAD_S, "rad/s")
                t_s = np.asarray(time, np.float64) * _h5_units(path, time, f"{where}/Time", TIME_UNITS_S, "us")
                _finite_rows(path, where, np.column_stack([t_s, acc_m_s2, gyro_rad_s]), 0)
                names = [case]
                config = group.get("Configuration")
                label = None if config is None else config.attrs.get("Label 0")
                if label is not None:
                    label = label.decode(errors="replace") if isinstance(label, bytes) else str(label)
                    if label.strip("\x00 "):
                        names.insert(0, label.strip("\x00 "))
                _increasing(path, where, t_s)
                streams.append(VendorStream(path, tuple(names), t_s, gyro_rad_s, acc_m_s2))
    except InputError:
        raise
    except (OSError, KeyError, TypeError, ValueError) as exc:
        raise InputError(path, f"unreadable HDF5 ({' '.join(str(exc).split())})") from None
    return tuple(streams)


SHIMMER_UNITS = {"ms": ("ms", TIME_UNITS_S), "m/(s^2)": ("m/s^2", ACC_UNITS_M_S2), "m/s^2": ("m/s^2", ACC_UNITS_M_S2),
                 "deg/s": ("deg/s", GYRO_UNITS_RAD_S), "degrees/s": ("deg/s", GYRO_UNITS_RAD_S)}


def read_shimmer_csv(path: Path) -> tuple[VendorStream, ...]:
    """A Shimmer Consensys CSV export: one VendorStream per device prefix (see the module docstring)."""
    first = _text_lines(path, 1)[0].strip().strip('"')
    delimiter = first.split("=", 1)[1] or "\t"
    delimiter = "\t" if delimiter in ("\\t", "tab") else delimiter[0]
    header, rows = _read_csv(path, 1, delimiter)
    units: list[str] = [""] * len(header)
    start = 3  # the line number of the first sample: after sep= and the names
    if rows and all(c.strip() in ("CAL", "RAW", "UNCAL", "") for c in rows[0]):
        rows, start = rows[1:], start + 1
    if rows and rows[0] and not _is_number(rows[0][0]):
        units = [c.strip() for c in rows[0]] + [""] * len(header)
        rows, start = rows[1:], start + 1
    if not rows:
        raise InputError(path, "no samples after the header rows")
    devices = sorted({m.group(1) for c in header if (m := re.match(r"^(.*?)_?Timestamp_Unix_CAL$", c))})
    if not devices:
        raise InputError(path, f"no <device>_Timestamp_Unix_CAL column (ms); columns found: "
                               f"{', '.join(header[:24])}")
    streams = []
    for device in devices:
        p = f"{device}_" if device else ""
        wide = [f"{p}Accel_WR_{a}_CAL" for a in "XYZ"]
        acc_names = wide if wide[0] in header else [f"{p}Accel_LN_{a}_CAL" for a in "XYZ"]
        names = [f"{p}Timestamp_Unix_CAL", *acc_names, *(f"{p}Gyro_{a}_CAL" for a in "XYZ")]
        columns = _need(path, header, names, f"device {device or 'in the file'}: timestamp ms, acceleration "
                                              f"m/s^2, gyro deg/s")
        values = _numbers(path, rows, columns, device or "samples", start)
        _finite_rows(path, device or "samples", values, start)
        scales = []
        for name, c, default in zip(names, columns, ["ms"] + ["m/(s^2)"] * 3 + ["deg/s"] * 3):
            unit = units[c] or default
            kind = SHIMMER_UNITS.get(unit)
            expected = SHIMMER_UNITS[default]
            if kind is None or kind[1] is not expected[1]:
                raise InputError(path, f"{name}: units {quote(unit)}; expected {default}")
            scales.append(kind[1][kind[0]])
        values = values * np.asarray(scales)
        ident = device.split("_", 1)[1] if device.lower().startswith("shimmer_") else device
        stream_names = tuple(dict.fromkeys(n for n in (ident, device, path.stem) if n))
        _increasing(path, stream_names[0], values[:, 0], start)
        streams.append(VendorStream(path, stream_names, values[:, 0], values[:, 4:7], values[:, 1:4]))
    return tuple(streams)


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def read_generic_csv(path: Path, layout: CsvLayout) -> tuple[VendorStream, ...]:
    """A CSV described by the map YAML's csv: section; one VendorStream per sensor_column value."""
    header, rows = _read_csv(path, layout.skip_rows, layout.delimiter)
    names = [layout.time, *layout.gyro, *layout.acc]
    columns = _need(path, header, names, "the columns csv: in the map names")
    start = layout.skip_rows + 2
    values = _numbers(path, rows, columns, "samples", start)
    _finite_rows(path, "samples", values, start)
    values = values * np.asarray([TIME_UNITS_S[layout.time_unit]] + [GYRO_UNITS_RAD_S[layout.gyro_unit]] * 3
                                 + [ACC_UNITS_M_S2[layout.acc_unit]] * 3)
    if layout.sensor is None:
        groups = {path.stem: np.arange(len(rows))}
    else:
        (c,) = _need(path, header, [layout.sensor], "csv.sensor_column")
        labels = np.asarray([r[c].strip() if c < len(r) else "" for r in rows])
        groups = {str(s): np.flatnonzero(labels == s) for s in dict.fromkeys(labels)}
    streams = []
    for name, rows_of in groups.items():
        v = values[rows_of]
        _increasing(path, name or "(no sensor name)", v[:, 0], start)
        streams.append(VendorStream(path, (name,), v[:, 0], v[:, 1:4], v[:, 4:7]))
    return tuple(streams)


def read_imu_file(path: str | Path, imu_map: ImuMap | None = None) -> tuple[VendorStream, ...]:
    """Every device's stream in one IMU export file, whatever its format (`detect_format`)."""
    path = Path(path)
    imu_map = imu_map or ImuMap()
    regular_file(path, InputError, "IMU file not found")
    kind = detect_format(path, imu_map)
    if kind == "apdm_h5":
        streams = read_apdm_h5(path)
    elif kind == "shimmer_csv":
        streams = read_shimmer_csv(path)
    elif kind == "xsens_dot":
        streams = read_xsens_dot(path)
    elif kind == "xsens_mt":
        streams = read_xsens_mt(path, imu_map.rate_hz)
    else:
        streams = read_generic_csv(path, imu_map.csv)
    log.info("%s: %s, %d device%s (%s)", path, kind, len(streams), "s" * (len(streams) != 1),
             ", ".join(s.names[0] for s in streams))
    return streams


# --------------------------------------------------------------------------------------------------
# devices -> segments


def segment_of(stream: VendorStream, imu_map: ImuMap) -> str | None:
    """The segment (or SKIP) the map or the device's own label gives it; None where neither does."""
    by_key = {_key(k): v for k, v in imu_map.sensors.items()}
    for name in stream.names:
        if _key(name) in by_key:
            return by_key[_key(name)]
    for name in stream.names:
        text = re.sub(r"[_\-]", " ", name).strip().lower()
        for segment, aliases in SEGMENT_ALIASES.items():
            if text == segment.replace("_", " ") or text in aliases:
                return segment
    return None


def _check_one_clock(streams: list[tuple[str, VendorStream]]) -> None:
    """Every stream must share the others' clock: all spans overlap for at least half the shortest one."""
    first = max(s.t_s[0] for _, s in streams)
    last = min(s.t_s[-1] for _, s in streams)
    shortest = min(s.t_s[-1] - s.t_s[0] for _, s in streams)
    if last - first >= 0.5 * shortest:
        return
    spans = "; ".join(f"{seg} ({s.source.name} {s.names[0]}) {s.t_s[0]:.3f}-{s.t_s[-1]:.3f} s"
                      for seg, s in streams)
    raise InputError(streams[0][1].source, f"the IMU clocks cannot be aligned: the sensors' sample times do not "
                                           f"overlap ({spans}); record the sensors synchronised (one clock)")


def to_segments(streams: list[VendorStream] | tuple[VendorStream, ...], imu_map: ImuMap) -> tuple[ImuStream, ...]:
    """The leg IMU streams, named by segment, in records.IMU_SENSORS order; errors for a device mapped to
    no segment, a segment given twice, units that are not rad/s and m/s^2, sensors on different clocks."""
    where = imu_map.path
    chosen: dict[str, VendorStream] = {}
    for stream in streams:
        segment = segment_of(stream, imu_map)
        if segment is None:
            ids = ", ".join(quote(n) for n in stream.names)
            raise InputError(stream.source, f"device {ids} is mapped to no segment; add one of its names under "
                                            f"sensors: in {where or '--imu-map MAP.yaml'} with one of "
                                            f"{', '.join(IMU_SENSORS)} (or {SKIP} to leave it out)")
        if segment == SKIP:
            log.info("%s: device %s left out (mapped to %s)", stream.source, stream.names[0], SKIP)
            continue
        if segment in chosen:
            other = chosen[segment]
            raise InputError(stream.source, f"device {quote(stream.names[0])} and device {quote(other.names[0])} "
                                            f"({other.source.name}) are both {segment}; map each to its own segment")
        problem = imu_units_problem(f"device {stream.names[0]} ({segment})", stream.gyro_rad_s, stream.acc_m_s2)
        if problem is not None:
            raise InputError(stream.source, problem)
        chosen[segment] = stream
    if not chosen:
        raise InputError(where or (streams[0].source if streams else None), "no leg IMU left after the map "
                                                                             "(every device is mapped to none)")
    ordered = [(s, chosen[s]) for s in IMU_SENSORS if s in chosen]
    _check_one_clock(ordered)
    return tuple(ImuStream(sensor=seg, t_s=s.t_s, gyro_rad_s=s.gyro_rad_s, acc_m_s2=s.acc_m_s2)
                 for seg, s in ordered)


def read_imu_files(paths, imu_map: ImuMap) -> tuple[ImuStream, ...]:
    """Every file's devices, mapped to segments (`to_segments`)."""
    streams = [s for path in paths for s in read_imu_file(path, imu_map)]
    return to_segments(streams, imu_map)
