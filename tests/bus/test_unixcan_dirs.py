"""The directories and files of an ``immhil_unix`` channel against other users (issue 26).

A channel's directory, the base directory of named channels and the way to them must be the
user's (or root's) and not writable by others; a link that the user does not own is never
followed; a bus opens, writes or unlinks only files that a bus of the user made. Each refusal
is one line naming the path, its owner and mode, and the fix; the planted file outside (a
victim with the layout of a ring, so that a careless bus would map it and write frames into
it) stays untouched.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import socket
import stat
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import pytest

from immhil.bus.unixcan import (
    UnixCanBus,
    UnixCanInitializationError,
    UnixCanUnsafePathError,
    channel_directory,
    constants,
)
from immhil.bus.unixcan.utils import unlink_files

NOBODY = 65534  # another user: "nobody" on Debian and most Linux distributions
IS_ROOT = hasattr(os, "geteuid") and os.geteuid() == 0
as_root = pytest.mark.skipif(not IS_ROOT, reason="needs root to give files to another user")
STEM = "4242-deadbeef"  # the stem of a planted peer: a name a bus could have made


@pytest.fixture
def temp(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A private directory as ``tempfile.gettempdir()`` and no runtime directory: the base
    directory of named channels is ``<temp>/immhil-can-<uid>``."""
    d = tmp_path_factory.mktemp("t")
    monkeypatch.setattr(tempfile, "tempdir", str(d))
    monkeypatch.delenv("XDG_RUNTIME_DIR", raising=False)
    return d


def _ring_image() -> bytes:
    """The bytes of an empty ring of 16 slots (what a bus would accept as a peer's ring)."""
    d = tempfile.mkdtemp(prefix="immhil-img-")
    try:
        with (
            UnixCanBus(d, rx_buffer_frames=16) as bus,
            open(os.path.realpath(bus._ring.path), "rb") as fh,
        ):
            return fh.read()
    finally:
        shutil.rmtree(d, ignore_errors=True)


@pytest.fixture
def victim(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A file outside every channel, with a ring's layout."""
    path = tmp_path_factory.mktemp("outside") / "victim"
    path.write_bytes(_ring_image())
    return path


def _plant(directory: Path, target: Path) -> None:
    """A dead peer in ``directory``: its socket (nobody bound) and a ``.ring`` link to
    ``target``."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        sock.bind(str(directory / f"{STEM}.sock"))
    finally:
        sock.close()
    os.symlink(target, directory / f"{STEM}.ring")


def _tree(*roots: Path) -> dict[str, tuple[int, int, int]]:
    """What is under ``roots`` (links not followed): path -> (mode, size, mtime)."""
    out = {}
    for root in roots:
        for where, dirs, files in os.walk(root):
            for name in [*dirs, *files]:
                st = os.lstat(os.path.join(where, name))
                out[os.path.join(where, name)] = (st.st_mode, st.st_size, st.st_mtime_ns)
    return out


def _base(temp: Path) -> Path:
    return temp / f"immhil-can-{os.geteuid()}"


# -- the hostile directories -----------------------------------------------------------------
# each case makes the hostile state under ``temp`` (with a dead peer planted in the directory
# that a careless bus would use, its ring linked to the victim) and returns the channel and
# the words of the refusal


def _base_of_another_user(temp: Path, victim: Path) -> tuple[str, str]:
    (_base(temp) / "demo").mkdir(parents=True, mode=0o700)
    _plant(_base(temp) / "demo", victim)
    os.chmod(_base(temp), 0o700)
    os.chown(_base(temp), NOBODY, NOBODY)
    return (
        "demo",
        r"immhil-can-0: it belongs to another user \(owner uid 65534 \(nobody\), mode 0700\)",
    )


def _base_writable_by_others(temp: Path, victim: Path) -> tuple[str, str]:
    (_base(temp) / "demo").mkdir(parents=True, mode=0o700)
    _plant(_base(temp) / "demo", victim)
    os.chmod(_base(temp), 0o777)
    return "demo", r"immhil-can-\d+: others may write into it \(owner .*, mode 0777\); chmod 700"


def _base_is_a_link(temp: Path, victim: Path) -> tuple[str, str]:
    elsewhere = temp / "elsewhere"
    (elsewhere / "demo").mkdir(parents=True, mode=0o700)
    _plant(elsewhere / "demo", victim)
    os.symlink(elsewhere, _base(temp))
    return "demo", r"immhil-can-\d+: it is a symbolic link \(owner .*\), not a directory; remove"


def _file_in_place_of_the_base(temp: Path, victim: Path) -> tuple[str, str]:
    _base(temp).write_text("not a directory")
    return "demo", r"immhil-can-\d+: it exists and is not a directory \(owner .*, mode 0\d{3}\)"


def _channel_of_another_user(temp: Path, victim: Path) -> tuple[str, str]:
    (_base(temp) / "demo").mkdir(parents=True, mode=0o700)
    _plant(_base(temp) / "demo", victim)
    os.chown(_base(temp) / "demo", NOBODY, NOBODY)
    return "demo", r"/demo: it belongs to another user \(owner uid 65534 \(nobody\), mode 0700\)"


def _channel_writable_by_others(temp: Path, victim: Path) -> tuple[str, str]:
    (_base(temp) / "demo").mkdir(parents=True, mode=0o700)
    _plant(_base(temp) / "demo", victim)
    os.chmod(_base(temp) / "demo", 0o1777)
    return "demo", r"/demo: others may write into it \(owner .*, mode 1777\)"


def _channel_is_a_link(temp: Path, victim: Path) -> tuple[str, str]:
    elsewhere = temp / "elsewhere"
    elsewhere.mkdir(mode=0o700)
    _plant(elsewhere, victim)
    _base(temp).mkdir(mode=0o700)
    os.symlink(elsewhere, _base(temp) / "demo")
    return "demo", r"/demo: it is a symbolic link"


def _path_of_another_user(temp: Path, victim: Path) -> tuple[str, str]:
    chan = temp / "chan"
    chan.mkdir(mode=0o700)
    _plant(chan, victim)
    os.chown(chan, NOBODY, NOBODY)
    return str(chan), r"/chan: it belongs to another user \(owner uid 65534 \(nobody\)"


def _path_writable_by_group(temp: Path, victim: Path) -> tuple[str, str]:
    chan = temp / "chan"
    chan.mkdir()
    _plant(chan, victim)
    os.chmod(chan, 0o770)
    return str(chan), r"/chan: others may write into it \(owner .*, mode 0770\)"


def _path_is_a_link_of_another_user(temp: Path, victim: Path) -> tuple[str, str]:
    elsewhere = temp / "elsewhere"
    elsewhere.mkdir(mode=0o700)
    _plant(elsewhere, victim)
    os.symlink(elsewhere, temp / "chan")
    os.lchown(temp / "chan", NOBODY, NOBODY)
    return str(temp / "chan"), (
        r"/chan: a symbolic link on its path belongs to another user \(owner uid 65534 "
        r"\(nobody\), mode 0777\); such links are never followed"
    )


def _path_in_a_directory_writable_by_others(temp: Path, victim: Path) -> tuple[str, str]:
    shared = temp / "shared"
    (shared / "chan").mkdir(parents=True, mode=0o700)
    _plant(shared / "chan", victim)
    os.chmod(shared, 0o777)  # not sticky: anyone may rename the channel away
    return str(shared / "chan"), (
        r"/shared: a directory on its path is writable by others and not sticky \(owner .*, "
        r"mode 0777\); chmod go-w"
    )


def _file_in_place_of_the_path(temp: Path, victim: Path) -> tuple[str, str]:
    (temp / "chan").write_text("not a directory")
    return str(temp / "chan"), r"/chan: it exists and is not a directory"


HOSTILE = [
    pytest.param(_base_of_another_user, marks=as_root, id="base-of-another-user"),
    pytest.param(_base_writable_by_others, id="base-writable-by-others"),
    pytest.param(_base_is_a_link, id="base-is-a-link"),
    pytest.param(_file_in_place_of_the_base, id="file-in-place-of-the-base"),
    pytest.param(_channel_of_another_user, marks=as_root, id="channel-of-another-user"),
    pytest.param(_channel_writable_by_others, id="channel-writable-by-others"),
    pytest.param(_channel_is_a_link, id="channel-is-a-link"),
    pytest.param(_path_of_another_user, marks=as_root, id="path-of-another-user"),
    pytest.param(_path_writable_by_group, id="path-writable-by-group"),
    pytest.param(_path_is_a_link_of_another_user, marks=as_root, id="path-link-of-another-user"),
    pytest.param(_path_in_a_directory_writable_by_others, id="path-in-a-shared-directory"),
    pytest.param(_file_in_place_of_the_path, id="file-in-place-of-the-path"),
]


@pytest.mark.parametrize("make", HOSTILE)
def test_a_hostile_directory_is_refused_in_one_line_and_nothing_is_touched(
    temp: Path, victim: Path, make: Callable[[Path, Path], tuple[str, str]]
) -> None:
    channel, words = make(temp, victim)
    before_victim = victim.read_bytes()
    before = _tree(temp, victim.parent)
    with pytest.raises(UnixCanUnsafePathError, match=words) as info:
        can.Bus(interface="immhil_unix", channel=channel)
    text = str(info.value)
    assert "\n" not in text and text.startswith(f"channel {channel!r}: refusing ")
    assert isinstance(info.value, UnixCanInitializationError)
    assert isinstance(info.value, can.CanInitializationError)
    assert victim.read_bytes() == before_victim, "the file outside is untouched"
    assert _tree(temp, victim.parent) == before, "nothing was made, moved or removed"


def test_the_base_directory_is_per_user_and_private(temp: Path) -> None:
    with UnixCanBus("demo") as bus:
        assert bus.directory == _base(temp) / "demo" == channel_directory("demo")
        for d in (_base(temp), _base(temp) / "demo"):
            st = os.lstat(d)
            assert stat.S_ISDIR(st.st_mode) and st.st_uid == os.geteuid()
            assert stat.S_IMODE(st.st_mode) == 0o700
    assert os.listdir(_base(temp) / "demo") == []


def test_a_private_runtime_directory_is_preferred(
    temp: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``$XDG_RUNTIME_DIR`` (the user's own, mode 0700) holds the base directory; one that is
    not private, not the user's or a link is passed over for the temp directory."""
    runtime = temp / "run-user"
    runtime.mkdir(mode=0o700)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(runtime))
    assert channel_directory("demo") == runtime / "immhil-can" / "demo"
    with can.Bus(interface="immhil_unix", channel="demo") as a, UnixCanBus("demo") as b:
        a.send(can.Message(arbitration_id=0x181, data=b"\x01", is_extended_id=False))
        got = b.recv(5.0)
        assert got is not None and got.arbitration_id == 0x181
        assert a.directory == runtime / "immhil-can" / "demo"
    os.chmod(runtime, 0o755)
    assert channel_directory("demo") == _base(temp) / "demo"
    os.chmod(runtime, 0o700)
    os.symlink(runtime, temp / "run-link")
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(temp / "run-link"))
    assert channel_directory("demo") == _base(temp) / "demo"
    monkeypatch.setenv("XDG_RUNTIME_DIR", "relative/dir")
    assert channel_directory("demo") == _base(temp) / "demo"


def test_own_links_on_the_way_to_a_path_channel_are_followed(temp: Path) -> None:
    """A link of the user's own (or root's) is followed: the channel is where it points."""
    real = temp / "real"
    real.mkdir(mode=0o700)
    os.symlink(real, temp / "mine")
    with UnixCanBus(str(temp / "mine" / "chan")) as a, UnixCanBus(str(real / "chan")) as b:
        a.send(can.Message(arbitration_id=0x42, data=b"", is_extended_id=False))
        got = b.recv(5.0)
        assert got is not None and got.arbitration_id == 0x42
    assert stat.S_IMODE(os.lstat(real / "chan").st_mode) == 0o700


# -- planted files in the user's own channel -------------------------------------------------


def _shm_name(uid: int) -> str:
    return os.path.join(constants.SHM_DIR, f"{constants.SHM_PREFIX}{uid}-0123456789ab-{STEM}.ring")


@pytest.fixture
def planted_shm() -> Iterator[Callable[[bytes, int], Path]]:
    """Make a file in /dev/shm named as the memory of the planted ring, owned by ``uid``."""
    made: list[str] = []

    def make(content: bytes, uid: int) -> Path:
        if not os.path.isdir(constants.SHM_DIR):
            pytest.skip("no /dev/shm on this host")
        path = _shm_name(os.geteuid())
        with open(path, "wb") as fh:
            fh.write(content)
        made.append(path)
        os.chown(path, uid, uid)
        return Path(path)

    yield make
    for path in made:
        with_missing_ok(path)


def with_missing_ok(path: str) -> None:
    with contextlib.suppress(FileNotFoundError):
        os.unlink(path)


def _planted_cases() -> list:
    return [
        pytest.param("outside", id="ring-linked-outside"),
        pytest.param("shm-of-another-user", marks=as_root, id="ring-memory-of-another-user"),
        pytest.param("ring-file-of-another-user", marks=as_root, id="ring-file-of-another-user"),
    ]


@pytest.mark.parametrize("kind", _planted_cases())
def test_a_planted_ring_is_never_opened_written_or_unlinked(
    unix_channel: str, victim: Path, planted_shm, caplog: pytest.LogCaptureFixture, kind: str
) -> None:
    """A dead peer planted in the channel whose ring is no file a bus of the user made: the
    buses ignore it (a warning names it), never map it, and do not unlink what it points at
    (the previous transport unlinked the target of any ``.ring`` link of a dead peer)."""
    chan = Path(unix_channel)
    image = victim.read_bytes()
    if kind == "outside":
        _plant(chan, victim)
        target, words = victim, f"a link to {victim}, not to the memory of this ring"
    elif kind == "shm-of-another-user":
        target = planted_shm(image, NOBODY)
        _plant(chan, target)
        words = f"its memory {target} is not a file of uid 0 (root) (owner uid 65534 (nobody)"
    else:
        _plant(chan, victim)
        os.unlink(chan / f"{STEM}.ring")
        shutil.copy(victim, chan / f"{STEM}.ring")
        os.chown(chan / f"{STEM}.ring", NOBODY, NOBODY)
        target = chan / f"{STEM}.ring"
        words = "not a ring that a bus of uid 0 (root) made (owner uid 65534 (nobody)"
    with caplog.at_level(logging.WARNING, logger="immhil.bus.unixcan"):
        a, b = UnixCanBus(unix_channel), UnixCanBus(unix_channel)
        try:
            for i in range(3):
                a.send(can.Message(arbitration_id=0x100 + i, data=bytes(8), is_extended_id=False))
            got = [b.recv(5.0) for _ in range(3)]
            assert [m.arbitration_id for m in got] == [0x100, 0x101, 0x102]
            assert a.peers_refused == 1 and a.peers_lost == 0
            unlink_files(str(chan / STEM))  # what a bus does with a dead peer's files
        finally:
            a.shutdown()
            b.shutdown()
    assert target.read_bytes() == image, "never written"
    assert os.path.lexists(chan / f"{STEM}.ring") and os.path.lexists(chan / f"{STEM}.sock")
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any(words in w for w in warned), warned
    assert sum(f"{STEM}.ring" in w for w in warned) == 2, "once per bus that looked, once more"


def test_a_peer_whose_ring_was_swapped_for_a_link_outside_is_dropped_without_unlinking_it(
    unix_bus_factory, unix_channel: str, victim: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A peer that was genuine when it joined, then died with its ring link replaced by one to
    a file outside: the sender drops it and leaves its files and the file outside alone."""
    a = unix_bus_factory()
    ghost = UnixCanBus(unix_channel)
    ring_path, memory = ghost._ring.path, os.path.realpath(ghost._ring.path)
    assert ghost._own_path in a.peers  # its ring mapped by the sender
    ghost._sock.close()  # a crash
    ghost._sock = None
    os.unlink(ghost._ring.path)
    os.symlink(victim, ghost._ring.path)
    image = victim.read_bytes()
    with caplog.at_level(logging.WARNING, logger="immhil.bus.unixcan"):
        a.send(can.Message(arbitration_id=0x2, data=b"", is_extended_id=False))
    assert a.peers_lost == 1 and ghost._own_path not in a.peers
    assert os.path.lexists(ghost._own_path)
    assert victim.read_bytes() == image and os.path.islink(ghost._ring.path)
    assert any("not to the memory of this ring" in r.getMessage() for r in caplog.records)
    ghost.shutdown()
    os.unlink(ring_path)
    with_missing_ok(memory)


def test_the_bus_unlinks_only_the_files_it_made(unix_channel: str, victim: Path) -> None:
    """Its own files swapped for others (a link to a file outside in place of its ring, a
    file in place of its socket): shut down, the bus leaves them, and removes its memory."""
    bus = UnixCanBus(unix_channel, can_filters=[{"can_id": 0x181, "can_mask": 0x7FF}])
    ring_path = bus._ring.path
    memory = os.path.realpath(ring_path)
    flt = bus._own_path[: -len(".sock")] + ".flt"
    assert os.path.isfile(flt)
    os.unlink(ring_path)
    os.symlink(victim, ring_path)
    os.unlink(bus._own_path)
    Path(bus._own_path).write_text("someone else's")
    image = victim.read_bytes()
    bus.shutdown()
    assert victim.read_bytes() == image and os.path.islink(ring_path)
    assert Path(bus._own_path).read_text() == "someone else's"
    assert not os.path.exists(flt) and not os.path.exists(memory)


# -- another user, for real ------------------------------------------------------------------


def _hostile_user(shared: Path, victim: Path, own: Path) -> None:
    """What the other user prepares (in a process of its own, as uid 65534)."""

    def plant(directory: Path) -> None:
        _plant(directory, victim)

    base = shared / "immhil-can-0"  # root's base directory of named channels, made first
    (base / "demo").mkdir(parents=True)
    os.chmod(base, 0o777)
    os.chmod(base / "demo", 0o777)
    plant(base / "demo")
    (shared / "chan").mkdir(mode=0o700)  # a path channel of its own
    plant(shared / "chan")
    (shared / "open").mkdir()  # a directory anyone may write into
    os.chmod(shared / "open", 0o777)
    os.symlink(own, shared / "link")  # a link to a directory of root's


def _as_user(uid: int, fn: Callable[[], None]) -> str:
    """Run ``fn`` in a forked process as ``uid`` (setgid, setuid): "" if it went through, else
    the error (starting with "setuid:" where the process could not become ``uid``)."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: never returns into pytest
        code, stage = 1, "setuid"
        try:
            os.close(r)
            os.setgroups([])
            os.setgid(uid)
            os.setuid(uid)
            if (os.getuid(), os.geteuid()) != (uid, uid):
                raise OSError(f"still uid {os.getuid()}")
            stage = "run"
            fn()
            code = 0
        except BaseException as err:  # noqa: BLE001 - reported to the parent
            os.write(w, f"{stage}: {type(err).__name__}: {err}".encode())
        finally:
            os._exit(code)
    os.close(w)
    with os.fdopen(r, "rb") as fh:
        text = fh.read().decode()
    _, status = os.waitpid(pid, 0)
    return "" if os.waitstatus_to_exitcode(status) == 0 else text or f"run: status {status}"


@pytest.fixture
def shared_temp(monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """A temp directory like /tmp (sticky, writable by everyone), as ``gettempdir()``."""
    d = Path(tempfile.mkdtemp(prefix="immhil-shared-", dir="/tmp"))
    os.chmod(d, 0o1777)
    monkeypatch.setattr(tempfile, "tempdir", str(d))
    monkeypatch.delenv("XDG_RUNTIME_DIR", raising=False)
    yield d
    shutil.rmtree(d, ignore_errors=True)


def test_another_user_who_made_the_directories_first_gets_nothing(
    shared_temp: Path, tmp_path_factory: pytest.TempPathFactory
) -> None:
    """An unprivileged user (uid 65534, a process of its own) prepares everything it can in
    the shared temp directory before root opens its buses: root's bus refuses each with one
    line and never writes or unlinks the planted target (a root-only file)."""
    if not IS_ROOT:
        pytest.skip("needs root to run a process as another user (uid 65534)")
    own = tmp_path_factory.mktemp("root-own")
    victim = tmp_path_factory.mktemp("root-only") / "victim"
    victim.write_bytes(_ring_image())
    image = victim.read_bytes()
    failed = _as_user(NOBODY, lambda: _hostile_user(shared_temp, victim, own))
    if failed.startswith("setuid:"):
        pytest.skip(f"cannot become uid {NOBODY}: {failed}")
    assert failed == "", failed
    assert os.lstat(shared_temp / "chan").st_uid == NOBODY
    cases = [
        ("demo", "immhil-can-0: it belongs to another user (owner uid 65534 (nobody), mode 0777)"),
        (str(shared_temp / "chan"), "chan: it belongs to another user (owner uid 65534"),
        (str(shared_temp / "open" / "chan"), "open: a directory on its path belongs to another"),
        (str(shared_temp / "link"), "link: a symbolic link on its path belongs to another user"),
    ]
    before = _tree(shared_temp)
    for channel, words in cases:
        with pytest.raises(UnixCanUnsafePathError) as info:
            UnixCanBus(channel)
        assert words in str(info.value) and "\n" not in str(info.value)
    assert victim.read_bytes() == image, "never written"
    assert _tree(shared_temp) == before, "nothing made or removed in the other user's files"
    assert os.listdir(own) == []
    # a path of root's own is not disturbed by any of it
    with UnixCanBus(str(own / "chan")) as a, UnixCanBus(str(own / "chan")) as b:
        a.send(can.Message(arbitration_id=0x7, data=b"", is_extended_id=False))
        assert b.recv(5.0) is not None
