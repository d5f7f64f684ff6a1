"""Recorded CDR bytes -> message objects, by the definitions a bag itself holds.

A bag carries the ``ros2msg`` definition of every type it recorded. Decoding by that definition
(with mcap-ros2-support, Foxglove's Python decoder) instead of by the message classes installed
now keeps bags readable after a message gains fields, and needs no ROS installation: the run
report and the offline re-run read bags this way. Types a bag has no definition for are decoded
by the installed ``.msg`` files (``msgdefs.full_definition``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

from deepforge_ros.io.bag.errors import BagError
from deepforge_ros.io.msgdefs import full_definition, normalize_type_name

Decode = Callable[[bytes], Any]


class MessageDecoder:
    """Decode recorded messages of any type, each by its recorded (or installed) definition.

    Args:
        definitions: ``ros2msg`` definition text per type name (``pkg/msg/Type``), as a bag's
            schemas hold them; types missing here fall back to the installed definition.
    """

    def __init__(self, definitions: Mapping[str, str] | None = None) -> None:
        self._definitions = {normalize_type_name(name): text
                             for name, text in (definitions or {}).items()}
        self._decoders: dict[str, Decode] = {}

    def decoder(self, type_name: str) -> Decode:
        """The decoding function of one type (built once, then cached).

        Raises:
            BagError: no definition of the type, or one that does not parse.
        """
        name = normalize_type_name(type_name)
        cached = self._decoders.get(name)
        if cached is not None:
            return cached
        from mcap.records import Schema
        from mcap_ros2.decoder import DecoderFactory

        text = self._definitions.get(name)
        if text is None:
            try:
                text = full_definition(name)
            except LookupError as error:
                raise BagError(f"no definition of message type {name}: {error}") from None
        schema = Schema(id=1, name=name, encoding="ros2msg", data=text.encode())
        try:
            decode = DecoderFactory().decoder_for("cdr", schema)
        except Exception as error:  # noqa: BLE001 - any parse failure is a bad definition
            raise BagError(f"definition of {name} does not parse: {error}") from None
        if decode is None:
            raise BagError(f"no CDR decoder for message type {name}")
        self._decoders[name] = decode
        return decode

    def __call__(self, type_name: str, data: bytes) -> Any:
        """Decode one message's CDR bytes.

        Raises:
            BagError: the type has no definition, or the bytes do not decode by it.
        """
        decode = self.decoder(type_name)
        try:
            return decode(data)
        except Exception as error:  # noqa: BLE001 - truncated or garbled CDR
            raise BagError(f"a {normalize_type_name(type_name)} message does not decode: "
                           f"{error}") from None


def bag_decoder(path: Any) -> MessageDecoder:
    """A decoder by the definitions recorded in the bag at ``path`` (a directory or .mcap)."""
    from deepforge_ros.io.bag.reader import BagReader

    with BagReader(path) as reader:
        return MessageDecoder(reader.definitions())
