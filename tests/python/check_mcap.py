"""Reads an MCAP recording with Foxglove's mcap reader (not ours) and prints
one JSON object: messages per topic, the schema of each topic, and how many
messages are not valid against their channel's JSON Schema.

    check_mcap.py FILE            a complete file (summary, footer)
    check_mcap.py --stream FILE   read as a stream, up to where it is cut
"""

import json
import sys
from collections import Counter

import jsonschema
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.records import Channel, Message, Schema


def main():
    stream = sys.argv[1] == "--stream"
    path = sys.argv[-1]
    counts, schemas, invalid, errors = Counter(), {}, 0, []
    validators = {}
    with open(path, "rb") as f:
        if stream:
            channels, schema_recs = {}, {}
            try:
                for rec in StreamReader(f, skip_magic=False).records:
                    if isinstance(rec, Schema):
                        schema_recs[rec.id] = rec
                    elif isinstance(rec, Channel):
                        channels[rec.id] = rec
                    elif isinstance(rec, Message):
                        ch = channels[rec.channel_id]
                        yield_msg = (schema_recs.get(ch.schema_id), ch, rec)
                        invalid += check(yield_msg, counts, schemas, validators, errors)
            except (McapError, EOFError, Exception) as e:  # the cut
                errors.append(f"stream ends: {type(e).__name__}")
        else:
            for item in make_reader(f).iter_messages():
                invalid += check(item, counts, schemas, validators, errors)
    print(json.dumps({"counts": counts, "schemas": schemas, "invalid": invalid, "errors": errors[:5]}))


def check(item, counts, schemas, validators, errors):
    schema, channel, message = item
    counts[channel.topic] += 1
    if channel.topic not in schemas:
        schemas[channel.topic] = {
            "name": schema.name,
            "encoding": schema.encoding,
            "message_encoding": channel.message_encoding,
        }
    if schema.id not in validators:
        s = json.loads(schema.data)
        jsonschema.Draft202012Validator.check_schema(s)
        validators[schema.id] = jsonschema.Draft202012Validator(s)
    try:
        validators[schema.id].validate(json.loads(message.data))
        return 0
    except Exception as e:
        errors.append(f"{channel.topic}: {e}")
        return 1


if __name__ == "__main__":
    main()
