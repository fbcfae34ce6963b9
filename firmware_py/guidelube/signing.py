"""Signed model envelopes: Ed25519 keys, the canonical manifest, signing and checking.

An envelope carries one model file to a box:

    {"format": "guidelube-fis-envelope", "format_version": 1,
     "manifest": {"model_id", "role": "friction"|"current", "axis": "z"|"x",
                  "version": int (only grows), "created", "expires" (RFC 3339, UTC),
                  "machine_type", "sha256": hex of the model file's bytes},
     "signature": {"alg": "ed25519", "key_id": hex, "value": base64},
     "model_b64": base64 of the model file's bytes}

The signature is over the canonical JSON of the manifest exactly as carried (keys sorted,
no spaces, UTF-8), so any change to a manifest field breaks it; the manifest's sha256 then
binds the model bytes. A key's id is the first 16 hex digits of the SHA-256 of its raw
32-byte public key. The trust store is a directory of PEM public keys (`*.pem`); a box holds
at least two so a signing key can be rolled over without a gap.

This module checks what cryptography and the manifest can tell (signature, key, machine
type, expiry, version, hash). Whether the model itself is a valid, sane FIS is checked by
guidelube.rollout, which knows the FIS part.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import json
import os
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from guidelube.errors import GuidelubeError, InputRefused
from guidelube.limits import MAX_MODEL_FILE_BYTES, MAX_REASON_CHARS, printable_line

ENVELOPE_FORMAT = "guidelube-fis-envelope"
ENVELOPE_FORMAT_VERSION = 1
# A model file larger than this is refused before it is decoded (a FIS file is kilobytes).
MAX_MODEL_BYTES = MAX_MODEL_FILE_BYTES
# An envelope file: the model in base64 plus a manifest and a signature.
MAX_ENVELOPE_BYTES = MAX_MODEL_BYTES * 4 // 3 + 64 * 1024

RejectReason = Literal[
    "malformed",
    "no_signature",
    "unknown_key",
    "bad_signature",
    "wrong_machine_type",
    "version_not_newer",
    "expired",
    "not_yet_valid",
    "hash_mismatch",
    "schema",
    "sanity",
]


class EnvelopeRejected(InputRefused):
    """A model envelope that must not be installed; `reason` is a stable code.

    `detail` is one printable line of at most MAX_REASON_CHARS, whatever the envelope
    carried (it goes into a durable event). `manifest` is set only once the signature has
    been checked: until then nothing in the envelope is believed, nor recorded."""

    def __init__(
        self, reason: RejectReason, detail: str, manifest: Manifest | None = None
    ) -> None:
        detail = printable_line(detail, MAX_REASON_CHARS)
        super().__init__(f"model update rejected ({reason}): {detail}")
        self.reason: RejectReason = reason
        self.detail = detail
        self.manifest = manifest


class Manifest(BaseModel):
    # defer_build: built at the first model update, not when a box with a trust store starts
    model_config = ConfigDict(extra="forbid", frozen=True, defer_build=True)

    model_id: str = Field(min_length=1, max_length=128)
    role: Literal["friction", "current"]
    axis: Literal["z", "x"]
    version: int = Field(ge=1, le=2**53)
    created: datetime
    expires: datetime
    machine_type: str = Field(min_length=1, max_length=64)
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")

    @property
    def slot(self) -> str:
        """The config key this model fills: friction_z, current_x, ..."""
        return f"{self.role}_{self.axis}"


def canonical_json(value: Any) -> bytes:
    return json.dumps(
        value, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False
    ).encode("utf-8")


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def key_id(public_key: Ed25519PublicKey) -> str:
    raw = public_key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return hashlib.sha256(raw).hexdigest()[:16]


def rfc3339(t: datetime) -> str:
    return t.astimezone(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


# -- keys -------------------------------------------------------------------------------


def generate_keypair(directory: str | Path, name: str) -> tuple[Path, Path]:
    """Write NAME.key (PKCS8 PEM, mode 0600) and NAME.pem (public); refuse to overwrite."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    private_path, public_path = d / f"{name}.key", d / f"{name}.pem"
    for p in (private_path, public_path):
        if p.exists():
            raise GuidelubeError(f"{p}: exists already; not overwriting a key")
    key = Ed25519PrivateKey.generate()
    private_pem = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    fd = os.open(private_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(private_pem)
    public_path.write_bytes(
        key.public_key().public_bytes(
            serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo
        )
    )
    return private_path, public_path


def load_private_key(path: str | Path) -> Ed25519PrivateKey:
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise GuidelubeError(f"{p}: cannot read private key: {exc.strerror}") from None
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError) as exc:
        raise GuidelubeError(f"{p}: not a PEM private key: {exc}") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise GuidelubeError(f"{p}: not an Ed25519 private key")
    return key


def load_public_key(path: str | Path) -> Ed25519PublicKey:
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise GuidelubeError(f"{p}: cannot read public key: {exc.strerror}") from None
    try:
        key = serialization.load_pem_public_key(data)
    except (ValueError, TypeError) as exc:
        raise GuidelubeError(f"{p}: not a PEM public key: {exc}") from None
    if not isinstance(key, Ed25519PublicKey):
        raise GuidelubeError(f"{p}: not an Ed25519 public key")
    return key


@dataclass(frozen=True)
class TrustStore:
    keys: dict[str, Ed25519PublicKey]

    @classmethod
    def from_dir(cls, directory: str | Path) -> TrustStore:
        d = Path(directory)
        if not d.is_dir():
            raise GuidelubeError(f"{d}: trust store directory not found")
        keys = {}
        for p in sorted(d.glob("*.pem")):
            k = load_public_key(p)
            keys[key_id(k)] = k
        if not keys:
            raise GuidelubeError(f"{d}: trust store holds no public key (*.pem)")
        return cls(keys)

    @classmethod
    def of(cls, *public_keys: Ed25519PublicKey) -> TrustStore:
        return cls({key_id(k): k for k in public_keys})


# -- envelopes --------------------------------------------------------------------------


def sign_envelope(
    model_bytes: bytes,
    private_key: Ed25519PrivateKey,
    *,
    model_id: str,
    role: str,
    axis: str,
    version: int,
    machine_type: str,
    created: datetime,
    expires: datetime,
) -> dict[str, Any]:
    """Build and sign an envelope for `model_bytes`."""
    manifest = {
        "model_id": model_id,
        "role": role,
        "axis": axis,
        "version": version,
        "created": rfc3339(created),
        "expires": rfc3339(expires),
        "machine_type": machine_type,
        "sha256": sha256_hex(model_bytes),
    }
    try:
        Manifest.model_validate(manifest)
    except ValidationError as exc:
        raise GuidelubeError(f"cannot sign: manifest invalid: {_first_error(exc)}") from None
    signature = private_key.sign(canonical_json(manifest))
    return {
        "format": ENVELOPE_FORMAT,
        "format_version": ENVELOPE_FORMAT_VERSION,
        "manifest": manifest,
        "signature": {
            "alg": "ed25519",
            "key_id": key_id(private_key.public_key()),
            "value": base64.b64encode(signature).decode("ascii"),
        },
        "model_b64": base64.b64encode(model_bytes).decode("ascii"),
    }


@dataclass(frozen=True)
class VerifiedEnvelope:
    manifest: Manifest
    model_bytes: bytes
    key_id: str


def _first_error(exc: ValidationError) -> str:
    err = exc.errors()[0]
    loc = ".".join(str(p) for p in err.get("loc", ())) or "manifest"
    return f"{loc}: {err.get('msg', 'invalid')}"


def verify_envelope(
    envelope: Any,
    trust: TrustStore,
    *,
    machine_type: str | None,
    now: float,
    current_version: int | None = None,
) -> VerifiedEnvelope:
    """Check an envelope; return the manifest and model bytes, or raise EnvelopeRejected.

    Order matters: nothing in the manifest is believed before its signature is checked.
    `machine_type` None skips that check (offline `fis verify` without --machine-type);
    `current_version` is the highest version this box has accepted for the model's slot.
    """
    if not isinstance(envelope, dict):
        raise EnvelopeRejected("malformed", "envelope is not a JSON object")
    if envelope.get("format") != ENVELOPE_FORMAT:
        raise EnvelopeRejected("malformed", f"format must be {ENVELOPE_FORMAT!r}")
    if envelope.get("format_version") != ENVELOPE_FORMAT_VERSION:
        raise EnvelopeRejected(
            "malformed",
            f"format_version {printable_line(repr(envelope.get('format_version')), 40)} "
            "is not supported",
        )
    raw_manifest = envelope.get("manifest")
    if not isinstance(raw_manifest, dict):
        raise EnvelopeRejected("malformed", "manifest missing or not an object")
    sig = envelope.get("signature")
    if sig is None or sig == {} or sig == "":
        raise EnvelopeRejected("no_signature", "the envelope carries no signature")
    if not isinstance(sig, dict) or not isinstance(sig.get("value"), str) or not sig["value"]:
        raise EnvelopeRejected("no_signature", "signature.value missing")
    if sig.get("alg") != "ed25519":
        raise EnvelopeRejected(
            "bad_signature",
            f"signature alg {printable_line(repr(sig.get('alg')), 40)} is not ed25519",
        )
    kid = sig.get("key_id")
    if not isinstance(kid, str) or kid not in trust.keys:
        raise EnvelopeRejected(
            "unknown_key", f"key {printable_line(repr(kid), 40)} is not in the trust store"
        )
    try:
        signature = base64.b64decode(sig["value"], validate=True)
    except (binascii.Error, ValueError):
        raise EnvelopeRejected("bad_signature", "signature.value is not base64") from None
    try:
        message = canonical_json(raw_manifest)
    except (TypeError, ValueError, RecursionError):
        raise EnvelopeRejected("malformed", "manifest is not plain JSON") from None
    try:
        trust.keys[kid].verify(signature, message)
    except InvalidSignature:
        raise EnvelopeRejected(
            "bad_signature", f"signature does not match the manifest (key {kid})"
        ) from None
    try:
        manifest = Manifest.model_validate(raw_manifest)
    except ValidationError as exc:
        raise EnvelopeRejected("malformed", f"manifest {_first_error(exc)}") from None
    if manifest.created.tzinfo is None or manifest.expires.tzinfo is None:
        raise EnvelopeRejected("malformed", "manifest times must carry a time zone (Z)", manifest)
    if machine_type is not None and manifest.machine_type != machine_type:
        raise EnvelopeRejected(
            "wrong_machine_type",
            f"model is for {manifest.machine_type!r}, this machine is {machine_type!r}",
            manifest,
        )
    if manifest.expires.timestamp() <= now:
        raise EnvelopeRejected(
            "expired", f"manifest expired at {rfc3339(manifest.expires)}", manifest
        )
    # a little slack for clocks that disagree; a manifest from the far future is suspicious
    if manifest.created.timestamp() > now + 600:
        raise EnvelopeRejected(
            "not_yet_valid",
            f"manifest created {rfc3339(manifest.created)} is in the future",
            manifest,
        )
    if current_version is not None and manifest.version <= current_version:
        raise EnvelopeRejected(
            "version_not_newer",
            f"version {manifest.version} is not above the current {current_version} "
            f"for {manifest.slot}",
            manifest,
        )
    model_b64 = envelope.get("model_b64")
    if not isinstance(model_b64, str):
        raise EnvelopeRejected("malformed", "model_b64 missing or not a string", manifest)
    if len(model_b64) > MAX_MODEL_BYTES * 4 // 3 + 4:
        raise EnvelopeRejected(
            "malformed", f"model larger than {MAX_MODEL_BYTES} bytes", manifest
        )
    try:
        model_bytes = base64.b64decode(model_b64, validate=True)
    except (binascii.Error, ValueError):
        raise EnvelopeRejected("malformed", "model_b64 is not base64", manifest) from None
    actual = sha256_hex(model_bytes)
    if actual != manifest.sha256:
        raise EnvelopeRejected(
            "hash_mismatch",
            f"model sha256 {actual[:16]}... != manifest {manifest.sha256[:16]}...",
            manifest,
        )
    return VerifiedEnvelope(manifest, model_bytes, kid)
