"""Reads an althold recording in any of its formats with PyPI packages only, and prints each
channel's message count and the altitude of the first and last measurement.

    python3 -m venv target/pyenv
    target/pyenv/bin/pip install mcap==1.6.0 mcap-ros2-support==0.6.0
    target/pyenv/bin/python examples/python/read_recording.py RUN/recording.mcap

JSON channels (`recorder.encoding = "json"`) decode with `json.loads`; CDR channels ("cdr", a
`ros2msg` schema) with `mcap-ros2-support`'s decoder. Compressed chunks (zstd, lz4) are
decompressed by `mcap` itself.
"""

import json
import sys
from collections import Counter

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory


def field(message, name):
    """A field of a decoded message: a dict (JSON) or an object (CDR)."""
    return message[name] if isinstance(message, dict) else getattr(message, name)


def main(path):
    counts = Counter()
    altitudes = []
    factory = DecoderFactory()
    decoders = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if channel.message_encoding == "json":
                decoded = json.loads(message.data)
            else:
                if channel.id not in decoders:
                    decoders[channel.id] = factory.decoder_for(channel.message_encoding, schema)
                decoded = decoders[channel.id](message.data)
            counts[channel.topic] += 1
            if channel.topic == "drone/0/measurement":
                altitudes.append(field(decoded, "y_m"))
    for topic, n in sorted(counts.items()):
        print(f"{topic:28} {n:8} messages")
    if altitudes:
        print(f"altitude: first {altitudes[0]:.3f} m, last {altitudes[-1]:.3f} m")


if __name__ == "__main__":
    main(sys.argv[1])
