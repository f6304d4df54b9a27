"""Re-write the first N frames of a PLUS recording (pixels and every per-frame field kept verbatim).

    python tests/data/plus/trim.py SRC.igs.mha N OUT.igs.mha
"""
import sys

from usvs.pipeline.io.plus import read_plus_sequence
from usvs.pipeline.io.plus_write import PlusSequenceWriter


def trim(src: str, count: int, out: str):
    seq = read_plus_sequence(src)
    with PlusSequenceWriter(out, seq.spacing_mm) as w:
        for k in range(min(count, len(seq))):
            fields = seq.fields(k)
            t = float(fields.pop("Timestamp"))
            ok = fields.pop("ImageStatus", "OK") == "OK"
            w.append(seq.image(k, oriented=False), {}, t, fields, image_ok=ok)


if __name__ == "__main__":
    trim(sys.argv[1], int(sys.argv[2]), sys.argv[3])
