"""The wire schema (v3): every message zflock sends over Zenoh, versioned msgpack, validated
on decode.  One module per message family; every name is re-exported here, so callers
write ``wire.X`` whatever module holds it:

    header      the header, ``WireError``, ``Dims``, header prefixes, printable texts
    fields      the checked fields and the float blocks every family decodes
    rounds      ``meas`` and ``ctrl``, and the per-round codecs (compiled first)
    leader      ``leader_req`` and ``leader_state``
    records     the log records inside telemetry, the compiled packer and batch decoder
    telemetry   telemetry parts and ``TelemetryAssembler``
    events      events and the plant's health stats
    control     pause, resume, step, pace
    limits      ``Limits``, the largest payload of each type

The schema itself — every message's fields, the decoding checks, the header layout — is
docs/design.md, "Wire schema"; the compiled codec is zflock/net/_codec.pyx (its face
zflock/net/codec.py).
"""
from zflock.net.wire.control import CONTROL_CMDS, MAX_PACE, Control, decode_control, encode_control
from zflock.net.wire.events import (EVENT_KINDS, HEALTH_FIELDS, LEVELS, MAX_EVENT_BYTES, MAX_TEXT, Event, check_health,
                                    decode_event, encode_event)
from zflock.net.wire.fields import unpack_array
from zflock.net.wire.header import (MAX_MESSAGE_BYTES, SCHEMA_VERSION, SUPPORTED_VERSIONS, DigestMismatch, Dims,
                                    HeaderPrefixes, WireError, explain_header, has_header, header_prefix,
                                    header_prefixes, printable, sender_of, unpack)
from zflock.net.wire.leader import (MAX_LEADER_BATCH, decode_leader_request, decode_leader_states,
                                    encode_leader_request, encode_leader_states)
from zflock.net.wire.limits import Limits
from zflock.net.wire.records import (_pack_alpha, _record_default, pack_record, pack_round, unpack_alpha, unpack_record,
                                     unpack_records)
from zflock.net.wire.rounds import (CtrlDecoder, FollowerCodec, MeasEncoder, decode_measurement,
                                    decode_measurement_flat, decode_output, decode_output_block, encode_measurement,
                                    encode_output, encode_output_block)
from zflock.net.wire.telemetry import (PART_BYTES, TelemetryAssembler, TelemetryPart, decode_telemetry_part,
                                       encode_telemetry)

__all__ = [
    # header
    "SCHEMA_VERSION", "SUPPORTED_VERSIONS", "MAX_MESSAGE_BYTES", "WireError", "DigestMismatch", "Dims", "unpack",
    "sender_of", "header_prefix", "HeaderPrefixes", "header_prefixes", "has_header", "explain_header", "printable",
    # fields
    "unpack_array",
    # rounds
    "encode_measurement", "decode_measurement_flat", "decode_measurement", "encode_output", "encode_output_block",
    "decode_output_block", "decode_output", "MeasEncoder", "CtrlDecoder", "FollowerCodec",
    # leader
    "MAX_LEADER_BATCH", "encode_leader_request", "decode_leader_request", "encode_leader_states",
    "decode_leader_states",
    # records (and two private helpers the tests build odd records with)
    "pack_record", "pack_round", "unpack_alpha", "unpack_record", "unpack_records", "_record_default", "_pack_alpha",
    # telemetry
    "PART_BYTES", "TelemetryPart", "encode_telemetry", "decode_telemetry_part", "TelemetryAssembler",
    # events
    "MAX_TEXT", "MAX_EVENT_BYTES", "EVENT_KINDS", "LEVELS", "Event", "encode_event", "decode_event", "HEALTH_FIELDS",
    "check_health",
    # control
    "CONTROL_CMDS", "MAX_PACE", "Control", "encode_control", "decode_control",
    # limits
    "Limits",
]
