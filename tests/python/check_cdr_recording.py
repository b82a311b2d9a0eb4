"""Reads a CDR recording with PyPI packages only (`mcap`, `mcap-ros2-support`) and checks every
channel's every message against the JSON recording of the same seed (plain `mcap` and
`json.loads`): the same topics, the same count, the same values, field by field.

    python3 check_cdr_recording.py CDR.mcap JSON.mcap
"""

import json
import math
import sys

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory


def cdr_messages(path):
    out = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            assert channel.message_encoding == "cdr", channel.message_encoding
            assert schema.encoding == "ros2msg", schema.encoding
            out.setdefault(channel.topic, []).append((message.log_time, decoded))
    return out


def json_messages(path):
    out = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            assert channel.message_encoding == "json", channel.message_encoding
            out.setdefault(channel.topic, []).append((message.log_time, json.loads(message.data)))
    return out


def node_name(v):
    return bytes(v.bytes[: v.len]).decode()


def same(topic, key, j, c, names):
    """Whether JSON value `j` and CDR value `c` of field `key` say the same."""
    if j is None:  # NaN is null in JSON
        return isinstance(c, float) and math.isnan(c)
    if isinstance(j, str):
        if hasattr(c, "bytes"):  # a NodeName
            return node_name(c) == j
        if isinstance(c, str):
            return c == j
        # An enum the JSON writes by name (LinkEvent's direction, cause): one name per number.
        return names.setdefault((topic, key, c), j) == j
    return j == c


def main():
    cdr, js = cdr_messages(sys.argv[1]), json_messages(sys.argv[2])
    assert set(cdr) == set(js), (sorted(cdr), sorted(js))
    checked = 0
    names = {}
    for topic, messages in js.items():
        assert len(cdr[topic]) == len(messages), (topic, len(cdr[topic]), len(messages))
        for (jt, jm), (ct, cm) in zip(messages, cdr[topic]):
            assert jt == ct, (topic, jt, ct)
            for key, value in jm.items():
                field = key.lstrip("_")
                assert hasattr(cm, field), (topic, field)
                got = getattr(cm, field)
                assert same(topic, key, value, got, names), (topic, jt, key, value, got)
                checked += 1
    print(f"{len(js)} channels, {sum(len(m) for m in js.values())} messages, {checked} values agree")


if __name__ == "__main__":
    main()
