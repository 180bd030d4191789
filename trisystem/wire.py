"""gRPC plumbing every server of the runtime shares: handlers whose request parsing never raises, and status
details of a size a peer accepts.

The generated ``add_*Servicer_to_server`` functions parse requests with ``FromString``: bytes that are not the
request message make grpc answer UNKNOWN ("Unexpected DecodeError") before the servicer runs, and on a stream the
reader dies without a word. ``generic_handler`` parses leniently instead: the servicer receives an ``Unparsable``
naming the message type and the parse error, and answers INVALID_ARGUMENT with it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import grpc
from google.protobuf import message_factory
from google.protobuf.descriptor import ServiceDescriptor
from google.protobuf.message import DecodeError, Message

# Status details travel in HTTP/2 trailers, which peers cap at a few KiB (grpc's default: 8 KiB of metadata). An
# error that quotes a client's megabyte-long string would otherwise be lost, and the client would see another error.
MAX_DETAILS_CHARS = 2000

_HANDLER_FACTORIES = {
    (False, False): grpc.unary_unary_rpc_method_handler,
    (False, True): grpc.unary_stream_rpc_method_handler,
    (True, False): grpc.stream_unary_rpc_method_handler,
    (True, True): grpc.stream_stream_rpc_method_handler,
}


@dataclass(frozen=True)
class Unparsable:
    """What a servicer receives in place of a request whose bytes do not parse; ``reason`` says so."""

    reason: str


def status_details(text: str) -> str:
    """``text`` cut to ``MAX_DETAILS_CHARS``, saying how much was cut."""
    if len(text) <= MAX_DETAILS_CHARS:
        return text
    return f"{text[:MAX_DETAILS_CHARS]}... ({len(text) - MAX_DETAILS_CHARS} more characters)"


def lenient_parser(message_class: type[Message]) -> Callable[[bytes], Message | Unparsable]:
    """``message_class.FromString``, returning ``Unparsable`` instead of raising."""
    def parse(data: bytes) -> Message | Unparsable:
        try:
            return message_class.FromString(data)
        except DecodeError as e:
            return Unparsable(f"not a valid {message_class.DESCRIPTOR.full_name}: {e}")
    return parse


def _serialize(message: Message) -> bytes:
    return message.SerializeToString()


def generic_handler(descriptor: ServiceDescriptor, behaviours: Mapping[str, Callable[..., Any]]
                    ) -> grpc.GenericRpcHandler:
    """A handler for every RPC of ``descriptor``, each calling ``behaviours[method name]`` with requests parsed by
    ``lenient_parser`` (register it with ``server.add_generic_rpc_handlers``)."""
    handlers = {}
    for method in descriptor.methods:
        factory = _HANDLER_FACTORIES[(method.client_streaming, method.server_streaming)]
        handlers[method.name] = factory(behaviours[method.name],
                                        request_deserializer=lenient_parser(
                                            message_factory.GetMessageClass(method.input_type)),
                                        response_serializer=_serialize)
    return grpc.method_handlers_generic_handler(descriptor.full_name, handlers)
