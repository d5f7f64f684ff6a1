"""Application-level authentication of wait-time commands (SECURITY.md, "Authenticated commands").

The controller signs every ``WaitTimeCommand`` with an Ed25519 private key, and the press (and
every later verifier: the run report, ``replay --rerun``) holds only the public key.

What is signed is ``canonical(command)``: a domain-separation tag, then every field of the
command as the message carries it (workpiece id, stroke, wait, the whole plan, the predicted
cost and grain size, solve time, optimizer, model id, fallback flag, detail, stamp), the key id
and a sequence number, in a fixed binary layout. A copy with any field changed no longer
verifies. The sequence number increases with every command of one controller key (it starts at
the controller's wall-clock start time in ns, so it also increases across restarts of the
controller), and a verifier accepts each key's sequence numbers only in increasing order: a
replayed signed command, however old, is refused. The press also refuses signed commands whose
stamp lies implausibly far from its own clock.

Keys: ``generate_key_pair`` writes ``<name>.key`` (PKCS#8 PEM, mode 0600) and ``<name>.pub``
(SubjectPublicKeyInfo PEM); the key id is the first 8 bytes of the SHA-256 of the raw public
key, in hex. ``load_signer`` refuses a private key file that its group or others can read.

Measurements of finished parts (``PartMeasurement``) are signed the same way by the lab
(``MeasurementSigner``, ``canonical_measurement``: a domain tag of their own, every field but
the signature) and checked by the controller (``MeasurementVerifier``). They carry no sequence
number: the controller applies at most one measurement per part, so a replay changes nothing.

This module imports no rclpy: the nodes, the report and the tests use it as it is.
"""

from __future__ import annotations

import hashlib
import os
import stat
import struct
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Self

import numpy as np
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from deepforge_ros.control.correction import Measurement
from deepforge_ros.graph.data import DETAIL_MAX_CHARS, Command

DOMAIN_TAG = b"deepforge/WaitTimeCommand/ed25519/v1\x00"
MEASUREMENT_TAG = b"deepforge/PartMeasurement/ed25519/v1\x00"
KEY_ID_BYTES = 8
SIGNATURE_BYTES = 64
PRIVATE_SUFFIX = ".key"
PUBLIC_SUFFIX = ".pub"
RUN_PUBLIC_KEY_NAME = "controller.pub"  # beside a run's bag: the key its commands verify with
LAB_PUBLIC_KEY_NAME = "lab.pub"  # beside a run's bag: the key its lab's measurements verify with
NS = 1_000_000_000

PublicKeys = Mapping[str, Ed25519PublicKey]


class KeyFileError(ValueError):
    """A key file that cannot be used (missing, unreadable, wrong kind, too permissive)."""


# ---------------------------------------------------------------------------- encoding
def _text(value: str) -> bytes:
    data = value.encode("utf-8", errors="surrogatepass")
    return struct.pack(">I", len(data)) + data


def _f64(value: float) -> bytes:
    return struct.pack(">d", float(value))


def _f32(value: float) -> bytes:
    # As a float32 message field holds it (rounded, inf when out of range), big-endian.
    with np.errstate(over="ignore"):
        return np.float32(value).astype(">f4").tobytes()


def canonical(command: Command, key_id: str | None = None, sequence: int | None = None
              ) -> bytes:
    """The bytes a command's signature covers: every field the message carries.

    The layout is fixed: lengths prefixed, numbers big-endian, float32 fields as float32.

    Args:
        command: the command (its own ``key_id`` and ``sequence`` unless given here).
        key_id: overrides ``command.key_id`` (the signer fills it in).
        sequence: overrides ``command.sequence``.

    Returns:
        The byte string to sign or verify.
    """
    kid = command.key_id if key_id is None else key_id
    seq = command.sequence if sequence is None else sequence
    plan = command.planned_wait_times_s
    return b"".join((
        DOMAIN_TAG,
        _text(kid),
        struct.pack(">Q", seq & 0xFFFF_FFFF_FFFF_FFFF),
        struct.pack(">q", int(command.stamp_ns)),
        _text(command.workpiece_id),
        struct.pack(">B", int(command.stroke_index) & 0xFF),
        _f64(command.wait_time_s),
        struct.pack(">I", len(plan)), *(_f64(w) for w in plan),
        _f64(command.predicted_cost), _f64(command.predicted_violations),
        _f64(command.predicted_wait_cost), _f32(command.predicted_max_grain_size_um),
        _f32(command.solve_time_ms),
        _text(command.optimizer), _text(command.model_id),
        struct.pack(">?", bool(command.fallback)),
        _text(command.detail[:DETAIL_MAX_CHARS]),
    ))


def canonical_measurement(measurement: Measurement, key_id: str | None = None) -> bytes:
    """The bytes a measurement's signature covers: every field but the signature.

    Its own domain tag, so that no signed command is ever a valid signed measurement or the
    other way round; lengths prefixed, numbers big-endian, grain sizes as float64.

    Args:
        measurement: the measurement (its own ``key_id`` unless given here).
        key_id: overrides ``measurement.key_id`` (the signer fills it in).
    """
    m = measurement
    n = len(m.grain_size_um)
    return b"".join((
        MEASUREMENT_TAG,
        _text(m.key_id if key_id is None else key_id),
        _text(m.workpiece_id), _text(m.press_id), _text(m.method),
        struct.pack(">q", int(m.measured_at_ns)),
        struct.pack(">I", len(m.rows)), bytes(int(r) & 0xFF for r in m.rows),
        struct.pack(">I", len(m.cols)), bytes(int(c) & 0xFF for c in m.cols),
        struct.pack(">I", n), *(_f64(v) for v in m.grain_size_um),
    ))


# ---------------------------------------------------------------------------- keys
def key_id_of(public_key: Ed25519PublicKey) -> str:
    """The key id: the first 8 bytes of the SHA-256 of the raw 32-byte public key, in hex."""
    raw = public_key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return hashlib.sha256(raw).digest()[:KEY_ID_BYTES].hex()


def generate_key_pair(directory: Path | str, name: str = "controller",
                      overwrite: bool = False) -> tuple[Path, Path, str]:
    """Write a new Ed25519 key pair: ``<name>.key`` (mode 0600) and ``<name>.pub`` (0644).

    Args:
        directory: where to write (created, mode 0700, if missing).
        name: file stem.
        overwrite: replace existing files (otherwise an existing file is an error).

    Returns:
        (private key path, public key path, key id).

    Raises:
        KeyFileError: a file exists (and not ``overwrite``), or cannot be written.
    """
    folder = Path(directory)
    private_path = folder / f"{name}{PRIVATE_SUFFIX}"
    public_path = folder / f"{name}{PUBLIC_SUFFIX}"
    key = Ed25519PrivateKey.generate()
    private_pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                    serialization.NoEncryption())
    public_pem = key.public_key().public_bytes(serialization.Encoding.PEM,
                                               serialization.PublicFormat.SubjectPublicKeyInfo)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
    try:
        folder.mkdir(mode=0o700, parents=True, exist_ok=True)
        for path, data, mode in ((private_path, private_pem, 0o600),
                                 (public_path, public_pem, 0o644)):
            fd = os.open(path, flags, mode)
            try:
                os.fchmod(fd, mode)  # the umask must not loosen or tighten it
                os.write(fd, data)
            finally:
                os.close(fd)
    except FileExistsError as error:
        raise KeyFileError(f"{error.filename} exists (use --force to replace it)") from None
    except OSError as error:
        raise KeyFileError(f"cannot write the key pair in {folder}: {error.strerror}") from None
    return private_path, public_path, key_id_of(key.public_key())


def _read(path: Path, what: str) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise KeyFileError(f"{what} {path} not found") from None
    except OSError as error:
        raise KeyFileError(f"{what} {path} cannot be read: {error.strerror}") from None


def load_private_key(path: Path | str) -> Ed25519PrivateKey:
    """An Ed25519 private key from a PEM file that only its owner may read.

    Raises:
        KeyFileError: missing, readable by group or others, or not an Ed25519 private key.
    """
    file = Path(path)
    try:
        mode = file.stat().st_mode
    except FileNotFoundError:
        raise KeyFileError(f"private key file {file} not found") from None
    except OSError as error:
        raise KeyFileError(f"private key file {file}: {error.strerror}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise KeyFileError(f"private key file {file} is accessible by group or others (mode "
                           f"{stat.S_IMODE(mode):04o}); run: chmod 600 {file}")
    data = _read(file, "private key file")
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError) as error:
        raise KeyFileError(f"private key file {file} is not a PEM private key without a "
                           f"passphrase: {error}") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise KeyFileError(f"private key file {file} holds a {type(key).__name__}, not an "
                           "Ed25519 key")
    return key


def load_public_key(path: Path | str, allow_private: bool = True) -> Ed25519PublicKey:
    """An Ed25519 public key from a PEM file (a private key file gives its public key).

    A file that anyone may write is refused: whoever can write it decides which key is
    trusted (group-writable is let through: the default of user-private-group systems, umask
    002, on a checked-out file).

    Args:
        path: the PEM file.
        allow_private: accept a private key file (its public key); False for a verifier that
            must never hold the signer's private key (the controller and the lab's key).

    Raises:
        KeyFileError: missing, unreadable, writable by anyone, not an Ed25519 key, or a
            private key where ``allow_private`` is False.
    """
    file = Path(path)
    data = _read(file, "public key file")
    mode = file.stat().st_mode
    if mode & stat.S_IWOTH:
        raise KeyFileError(f"public key file {file} is writable by anyone (mode "
                           f"{stat.S_IMODE(mode):04o}); run: chmod 644 {file}")
    if b"PRIVATE KEY" in data:
        if not allow_private:
            raise KeyFileError(f"{file} is a private key: give the verifier only the public "
                               "key file (.pub); the private key stays with its signer")
        return load_private_key(file).public_key()
    try:
        key = serialization.load_pem_public_key(data)
    except (ValueError, TypeError) as error:
        raise KeyFileError(f"public key file {file} is not a PEM public key: {error}") from None
    if not isinstance(key, Ed25519PublicKey):
        raise KeyFileError(f"public key file {file} holds a {type(key).__name__}, not an "
                           "Ed25519 key")
    return key


def load_public_keys(paths: Iterable[Path | str], allow_private: bool = True
                     ) -> dict[str, Ed25519PublicKey]:
    """Key id -> public key for each file of ``paths`` (empty entries are skipped).

    Each file as ``load_public_key`` reads it.
    """
    keys: dict[str, Ed25519PublicKey] = {}
    for path in paths:
        if str(path).strip():
            key = load_public_key(Path(str(path).strip()), allow_private)
            keys[key_id_of(key)] = key
    return keys


def split_paths(text: str) -> list[str]:
    """A node parameter's comma-separated list of files."""
    return [part.strip() for part in text.split(",") if part.strip()]


# ---------------------------------------------------------------------------- sign, verify
class _Signer:
    """A holder of one private key and its key id."""

    def __init__(self, private_key: Ed25519PrivateKey) -> None:
        self._key = private_key
        self.key_id = key_id_of(private_key.public_key())

    @classmethod
    def from_file(cls, path: Path | str) -> Self:
        """A signer with the private key of a PEM file (``load_private_key``).

        Raises:
            KeyFileError: as ``load_private_key``.
        """
        return cls(load_private_key(path))


class CommandSigner(_Signer):
    """The controller's side: fills in key id, sequence number and signature.

    Args:
        private_key: the controller's key.
        first_sequence: the number before the first command's (default: the wall clock in ns
            now, so that a restarted controller continues above its earlier numbers).
    """

    def __init__(self, private_key: Ed25519PrivateKey, first_sequence: int | None = None
                 ) -> None:
        super().__init__(private_key)
        self.sequence = time.time_ns() if first_sequence is None else int(first_sequence)

    def sign(self, command: Command) -> Command:
        """``command`` with the next sequence number, this key's id and its signature."""
        self.sequence += 1
        signature = self._key.sign(canonical(command, self.key_id, self.sequence))
        return replace(command, key_id=self.key_id, sequence=self.sequence,
                       signature=signature)


def _signature_problem(keys: PublicKeys, what: str, key_id: str, signature: bytes,
                       content: Callable[[], bytes]) -> str | None:
    """Why ``signature`` by ``key_id`` does not prove ``content()`` (None: it does)."""
    if not signature:
        return f"unsigned {what} (no signature)"
    if key_id not in keys:
        trusted = ", ".join(sorted(keys)) or "none"
        return f"unknown key id {key_id[:40]!r} (trusted: {trusted})"
    if len(signature) != SIGNATURE_BYTES:
        return f"bad signature: {len(signature)} bytes, Ed25519 has {SIGNATURE_BYTES}"
    try:
        keys[key_id].verify(signature, content())
    except InvalidSignature:
        return (f"bad signature for key {key_id}: the content is not what the key's holder "
                "signed (a changed field, or a forgery)")
    return None


class MeasurementSigner(_Signer):
    """The lab's side: fills in a measurement's key id and signature.

    No sequence number: a measurement names one part, and the controller applies at most one
    measurement per part (``GrainCorrection.apply``), so a replayed one changes nothing.
    """

    def sign(self, measurement: Measurement) -> Measurement:
        """``measurement`` with this key's id and its signature."""
        signature = self._key.sign(canonical_measurement(measurement, self.key_id))
        return replace(measurement, key_id=self.key_id, signature=signature)


class MeasurementVerifier:
    """Checks that a measurement was signed by a trusted lab key and not changed since."""

    def __init__(self, keys: PublicKeys) -> None:
        self.keys = dict(keys)

    @classmethod
    def of(cls, keys: PublicKeys | None) -> MeasurementVerifier | None:
        """A verifier of ``keys``, or None when there are none.

        None: unsigned measurements are applied, as by a controller without
        ``measurement_public_keys``.
        """
        return cls(keys) if keys else None

    def verify(self, measurement: Measurement) -> str | None:
        """Why ``measurement`` must be refused as not authentic (None: accept it)."""
        return _signature_problem(self.keys, "measurement", measurement.key_id,
                                  measurement.signature,
                                  lambda: canonical_measurement(measurement))


@dataclass(frozen=True)
class StampWindow:
    """How far a command's stamp may lie from the verifier's clock (sim time)."""

    max_age_s: float = 120.0  # the contour a plan was computed from is at most this old
    max_ahead_s: float = 5.0  # nor this far in the future


DEFAULT_WINDOW = StampWindow()


class CommandVerifier:
    """Checks signature, key id and replay (increasing sequence per key) of commands."""

    def __init__(self, keys: PublicKeys, window: StampWindow | None = DEFAULT_WINDOW) -> None:
        self.keys = dict(keys)
        self.window = window
        self.last_sequence: dict[str, int] = {}

    def check_signature(self, command: Command) -> str | None:
        """Why ``command``'s signature does not prove it (None: it does); no replay check."""
        return _signature_problem(self.keys, "command", command.key_id, command.signature,
                                  lambda: canonical(command))

    def verify(self, command: Command, now_ns: int | None = None) -> str | None:
        """Why ``command`` must be refused as not authentic (None: accept it).

        An authentic command advances its key's sequence number, so the same command twice is
        refused.

        Args:
            command: the received command.
            now_ns: the verifier's clock (press sim time) for the stamp window; None: no check.

        Returns:
            The reason for refusing the command, or None to accept it.
        """
        reason = self.check_signature(command)
        if reason is not None:
            return reason
        last = self.last_sequence.get(command.key_id)
        if last is not None and command.sequence <= last:
            return (f"replayed command: sequence {command.sequence} of key {command.key_id} "
                    f"is not above the last accepted {last}")
        if now_ns is not None and self.window is not None:
            age_s = (now_ns - command.stamp_ns) / NS
            if age_s > self.window.max_age_s:
                return (f"stale command: stamped {age_s:.1f} s before the press's clock "
                        f"(at most {self.window.max_age_s:g} s)")
            if -age_s > self.window.max_ahead_s:
                return (f"command stamped {-age_s:.1f} s after the press's clock (at most "
                        f"{self.window.max_ahead_s:g} s)")
        self.last_sequence[command.key_id] = command.sequence
        return None
