"""Reads an events file with TensorBoard's own code and prints its scalars.

Usage: tb_read.py EVENTS_FILE
First every record is read with TensorBoard's record reader, which checks
both CRCs of each: a mismatch exits 3 with "data loss: ..." on stderr (the
loader TensorBoard's UI uses would stop quietly at such a record, taking it
for one still being written). Then the file is loaded as TensorBoard loads
it (each value as the scalars dashboard reads it; anything else exits 4)
and one JSON object is printed:
{"file_version": ..., "records": N, "scalars": [[step, tag, value], ...]}.
"""
import json
import sys

from tensorboard.backend.event_processing import event_file_loader
from tensorboard.compat import tf
from tensorboard.compat.tensorflow_stub import errors
from tensorboard.util import tensor_util


def checked_records(path):
    reader = tf.pywrap_tensorflow.PyRecordReader_New(path, 0, None)
    n = 0
    while True:
        try:
            reader.GetNext()
        except errors.OutOfRangeError:
            return n
        n += 1


def main(path):
    try:
        records = checked_records(path)
    except errors.DataLossError as err:
        print(f"data loss: {err}", file=sys.stderr)
        sys.exit(3)
    scalars = []
    file_version = None
    for e in event_file_loader.EventFileLoader(path).Load():
        if e.HasField("file_version"):
            file_version = e.file_version
        for v in e.summary.value:
            # The loader migrates simple_value summaries to the scalars
            # plugin's tensors, as TensorBoard's scalar dashboard reads them.
            if v.metadata.plugin_data.plugin_name != "scalars":
                print(f"{v.tag}: not a scalar summary", file=sys.stderr)
                sys.exit(4)
            scalars.append([e.step, v.tag, float(tensor_util.make_ndarray(v.tensor))])
    print(json.dumps({"file_version": file_version, "records": records, "scalars": scalars}))


if __name__ == "__main__":
    main(sys.argv[1])
