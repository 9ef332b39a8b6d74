"""The shipped EDS files: they load with canopen and say what the issue requires."""

from __future__ import annotations

from pathlib import Path

import canopen
import pytest
from canopen.objectdictionary import ODArray, ODRecord, ODVariable, import_od

import drives
from drives.objects import DATA_TYPES, SIGNALS, eds_path, load_object_dictionary
from hil.core.errors import ConfigError

U8, U16, U32, I8, I16, I32 = 0x5, 0x6, 0x7, 0x2, 0x3, 0x4


def test_eds_path_kinds() -> None:
    assert drives.eds_path() == eds_path("drive")
    assert Path(drives.eds_path()).name == "servo_drive.eds"
    assert Path(drives.eds_path("encoder")).name == "encoder.eds"
    for kind in ("drive", "encoder"):
        assert Path(drives.eds_path(kind)).is_file()


@pytest.mark.parametrize("kind", ["drive", "encoder"])
def test_eds_path_goes_to_canopen_as_it_is(kind: str) -> None:
    """canopen's import_od takes a str, not a Path: what eds_path returns works unconverted."""
    od = import_od(drives.eds_path(kind), 7)
    assert _var(od, 0x1000).default == (0x00020192 if kind == "drive" else 0x00020196)
    assert canopen.RemoteNode(7, drives.eds_path(kind)).id == 7


def test_eds_path_unknown_kind_names_the_choices() -> None:
    with pytest.raises(ConfigError, match=r"'gripper'.*'drive', 'encoder'"):
        drives.eds_path("gripper")


@pytest.mark.parametrize("kind", ["drive", "encoder"])
def test_loads_with_canopen(kind: str) -> None:
    path = str(eds_path(kind))
    od = import_od(path, 7)
    node = canopen.RemoteNode(7, path)
    assert _var(node.object_dictionary, 0x1000).default == _var(od, 0x1000).default
    # $NODEID resolved: EMCY COB-ID and serial number depend on the node id
    assert _var(od, 0x1014).default == 0x80 + 7
    serial = _var(od, 0x1018, 4).default
    assert serial is not None
    assert _var(import_od(path, 8), 0x1018, 4).default == serial + 1


def test_load_object_dictionary_reports_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        load_object_dictionary(tmp_path / "nope.eds", 1)
    bad = tmp_path / "bad.eds"
    bad.write_text("[1000]\nParameterName=x\n")
    with pytest.raises(ConfigError, match=r"bad\.eds"):
        load_object_dictionary(bad, 1)


def _var(od: canopen.ObjectDictionary, index: int, sub: int = 0) -> ODVariable:
    obj = od[index]
    var = obj if isinstance(obj, ODVariable) else obj[sub]
    assert isinstance(var, ODVariable)
    return var


DRIVE_OBJECTS = [
    # index, sub, data type, access, mappable, default
    (0x1000, 0, U32, "ro", False, 0x00020192),
    (0x1001, 0, U8, "ro", True, 0),
    (0x1003, 0, U8, "rw", False, 0),
    (0x1005, 0, U32, "rw", False, 0x80),
    (0x1006, 0, U32, "rw", False, 0),
    (0x1017, 0, U16, "rw", False, 0),
    (0x1016, 1, U32, "rw", False, 0),
    (0x1029, 1, U8, "rw", False, 0),
    (0x1018, 1, U32, "ro", False, 0x48494C00),
    (0x1018, 2, U32, "ro", False, 0x402),
    (0x1400, 1, U32, "rw", False, 0x205),
    (0x1401, 1, U32, "rw", False, 0x80000305),
    (0x1800, 1, U32, "rw", False, 0x40000185),
    (0x1800, 2, U8, "rw", False, 1),
    (0x6007, 0, I16, "rw", False, 1),
    (0x603F, 0, U16, "ro", True, 0),
    (0x6040, 0, U16, "rww", True, 0),
    (0x6041, 0, U16, "ro", True, 0),
    (0x605A, 0, I16, "rw", False, 2),
    (0x605E, 0, I16, "rw", False, 2),
    (0x6060, 0, I8, "rww", True, 0),
    (0x6061, 0, I8, "ro", True, 0),
    (0x6064, 0, I32, "ro", True, 0),
    (0x606C, 0, I32, "ro", True, 0),
    (0x6071, 0, I16, "rww", True, 0),
    (0x6072, 0, U16, "rw", True, 3000),
    (0x6076, 0, U32, "rw", False, 1000),
    (0x6077, 0, I16, "ro", True, 0),
    (0x6078, 0, I16, "ro", True, 0),
    (0x607A, 0, I32, "rww", True, 0),
    (0x6085, 0, U32, "rw", False, 13107200),
    (0x608F, 1, U32, "rw", False, 131072),
    (0x608F, 2, U32, "rw", False, 1),
    (0x6091, 1, U32, "rw", False, 1),
    (0x6091, 2, U32, "rw", False, 1),
    (0x60FF, 0, I32, "rww", True, 0),
    (0x6502, 0, U32, "ro", False, 0x380),
]


@pytest.mark.parametrize(("index", "sub", "dtype", "access", "mappable", "default"), DRIVE_OBJECTS)
def test_drive_objects(
    index: int, sub: int, dtype: int, access: str, mappable: bool, default: int
) -> None:
    var = _var(import_od(str(eds_path()), 5), index, sub)
    assert (var.data_type, var.access_type, var.pdo_mappable, var.default) == (
        dtype,
        access,
        mappable,
        default,
    )


def test_drive_limits() -> None:
    od = import_od(str(eds_path()), 5)
    for index, sub, low, high in (
        (0x6007, 0, 0, 3),
        (0x605A, 0, 0, 8),
        (0x605E, 0, 0, 4),
        (0x6072, 0, 0, 32767),
        (0x1029, 1, 0, 2),
        (0x608F, 1, 1, None),
    ):
        var = _var(od, index, sub)
        assert (var.min, var.max) == (low, high), hex(index)
    assert _var(od, 0x607D, 1).default == -(2**31)


def test_pdo_objects_are_records_with_eight_entries() -> None:
    # canopen's PdoMap.save iterates the mapping as a RECORD (an ARRAY would be read back as
    # empty after sub 0 = 0): CiA 301 defines PDO parameters as records.
    od = import_od(str(eds_path()), 5)
    for base in (0x1400, 0x1600, 0x1800, 0x1A00):
        for n in range(4):
            assert isinstance(od[base + n], ODRecord)
    for base in (0x1600, 0x1A00):
        record = od[base]
        assert isinstance(record, ODRecord)
        assert sorted(record.subindices) == list(range(9))
    history = od[0x1003]
    assert isinstance(history, ODArray)
    assert len(history.subindices) == 9


def test_encoder_objects() -> None:
    od = import_od(str(eds_path("encoder")), 9)
    assert _var(od, 0x1000).default == 0x00020196  # CiA 406 multi-turn absolute rotary encoder
    assert _var(od, 0x1018, 2).default == 0x406
    for index in (0x6000, 0x6001, 0x6002, 0x6003):
        assert _var(od, index).access_type == "rw"
    assert _var(od, 0x6004).data_type == U32
    assert _var(od, 0x6004).pdo_mappable
    assert _var(od, 0x1800, 1).default == 0x40000189
    assert _var(od, 0x1800, 2).default == 1
    assert _var(od, 0x1A00, 1).default == 0x60040020
    assert 0x1400 not in od


@pytest.mark.parametrize("kind", ["drive", "encoder"])
def test_signal_catalogue_agrees_with_the_eds(kind: str) -> None:
    od = import_od(str(eds_path(kind)), 5)
    seen = 0
    for sig in SIGNALS.values():
        if sig.index in od:
            var = _var(od, sig.index, sig.subindex)
            assert var.data_type == sig.data_type, sig.name
            assert var.pdo_mappable, sig.name
            assert DATA_TYPES[sig.data_type].bits == len(var)
            seen += 1
    assert seen >= (1 if kind == "encoder" else 12)
