"""Opens an althold recording with the PyPI `mcap` reader and checks it against what althold says
was published: every channel's schema, its message count, and its first and last messages.

usage: check_recording.py RECORDING.mcap EXPECTED.json
"""
import json
import sys

from mcap.reader import make_reader

JSON_TYPES = {"integer": int, "number": (int, float), "string": str, "null": type(None)}


def type_ok(value, declared):
    kinds = declared if isinstance(declared, list) else [declared]
    for k in kinds:
        t = JSON_TYPES[k]
        if isinstance(value, t) and not (k in ("integer", "number") and isinstance(value, bool)):
            return True
    return False


def main(path, expected_path):
    expected = json.load(open(expected_path))
    counts, first, last = {}, {}, {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None, "the file has a summary (it was closed properly)"
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        assert "config" in metadata["althold"], metadata.keys()
        for key in ("seed", "mode", "git_commit", "althold_version"):
            assert key in metadata["althold"], key
        for schema, channel, message in reader.iter_messages():
            topic = channel.topic
            assert channel.message_encoding == "json", topic
            assert schema.encoding == "jsonschema", topic
            sch = json.loads(schema.data)
            obj = json.loads(message.data)
            for req in sch["required"]:
                assert req in obj, f"{topic}: missing {req}"
            for key, value in obj.items():
                assert key in sch["properties"], f"{topic}: {key} not in the schema"
                assert type_ok(value, sch["properties"][key]["type"]), f"{topic}.{key} = {value!r}"
            counts[topic] = counts.get(topic, 0) + 1
            first.setdefault(topic, obj)
            last[topic] = obj
    total = sum(counts.values())
    assert summary.statistics.message_count == total, (summary.statistics.message_count, total)
    for topic, exp in expected["channels"].items():
        got = counts.get(topic, 0)
        assert got == exp["published"], f"{topic}: {got} messages, {exp['published']} published"
        if got:
            assert first[topic] == exp["first"], f"{topic} first: {first[topic]} != {exp['first']}"
            assert last[topic] == exp["last"], f"{topic} last: {last[topic]} != {exp['last']}"
    print(f"ok: {len(counts)} channels, {total} messages")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
