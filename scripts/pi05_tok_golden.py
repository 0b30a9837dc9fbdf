#!/usr/bin/env python3
"""Makes the tokenizer test data in crates/pi05/tests/data/tok/.

Run once, by hand, in a throwaway virtual environment (never in CI, never
with the project's own Python):

    python3 -m venv /tmp/spvenv
    /tmp/spvenv/bin/pip install sentencepiece numpy protobuf
    nice /tmp/spvenv/bin/python scripts/pi05_tok_golden.py

It writes, into crates/pi05/tests/data/tok/:

- tiny_bpe.model: a tiny SentencePiece BPE model trained here on the text
  below, with the PaliGemma (Gemma) tokenizer's options as far as they matter
  for encoding: BPE, byte_fallback, identity normaliser, no dummy prefix, no
  whitespace removal, split_digits, whitespace-only pieces allowed, and the
  Gemma special-piece layout <pad>=0, <eos>=1, <bos>=2, <unk>=3;
- tiny_bpe_variant.model: the same pieces with the other normaliser paths
  switched on (add_dummy_prefix, remove_extra_whitespaces), scores rounded so
  that many merges tie, and a few merged pieces marked UNUSED;
- tiny_bpe_nobyte.model: a separately trained model without byte_fallback
  (unknown characters become <unk>), with a dummy prefix put at the end
  (treat_whitespace_as_suffix);
- tiny_bpe_noescape.model: that model with escape_whitespaces off (spaces
  stay spaces, which no piece holds, so they become <unk>) and extra
  whitespace removed;
- golden.json: sentencepiece's encodings and decodings of many strings with
  all four models, and pi0.5/pi0 prompt tokenizations computed exactly as
  openpi's PaligemmaTokenizer.tokenize does them (numpy digitize on a float32
  state).

Everything is deterministic: training uses one thread and no sampling.
"""

import json
import os
import pathlib
import sys
import tempfile

import numpy as np
import sentencepiece as spm
from sentencepiece import sentencepiece_model_pb2 as model_pb2

OUT = pathlib.Path(__file__).resolve().parent.parent / "crates/pi05/tests/data/tok"

# --------------------------------------------------------------------------
# Training text: robot-task prompts, pi0.5-style state strings, digits and
# punctuation. One sentence per line (sentencepiece trains on lines, so "\n"
# never appears inside a sentence; it is a user-defined piece instead, and
# "\t" and other characters not below fall back to bytes).
# --------------------------------------------------------------------------
TRAINING_TEXT = """\
pick up the black bowl between the plate and the ramekin and place it on the plate
pick up the black bowl next to the ramekin and place it on the plate
pick up the black bowl from table center and place it on the plate
pick up the black bowl on the cookie box and place it on the plate
pick up the black bowl in the top drawer of the wooden cabinet and place it on the plate
pick up the alphabet soup and place it in the basket
pick up the cream cheese and place it in the basket
pick up the tomato sauce and place it in the basket
pick up the ketchup and place it in the basket
pick up the orange juice and place it in the basket
pick up the milk and place it in the basket
pick up the butter and place it in the basket
put both the alphabet soup and the tomato sauce in the basket
put both the cream cheese box and the butter in the basket
put the black bowl in the bottom drawer of the cabinet and close it
put the white mug on the left plate and put the yellow and white mug on the right plate
put the bowl on the stove
put the wine bottle on top of the cabinet
put the cream cheese in the bowl
open the middle drawer of the cabinet
open the top drawer and put the bowl inside
turn on the stove and put the moka pot on it
push the plate to the front of the stove
pick up the book and place it in the back compartment of the caddy
fold the towel in half, then fold it again
wipe the table with the sponge
stack the red block on the blue block
move the green cube to the left of the red cube
Task: pick up the red cup, State: 128 127 255 0 3 64 200 17;
Task: open the drawer, State: 0 1 2 3 4 5 6 7 8 9;
Task: put the spoon in the sink, State: 255 254 253 100 99 98;
Action: move the arm
Task: close the lid, State: 12 34 56 78 90 123 145 167 189 210 232 244;
The robot picked up 2 cups, 3 bowls and 14 spoons.
Step 1: grasp. Step 2: lift! Step 3: place?
Is the drawer open? Yes; it is.
"Put it there," she said. (Quickly, please!)
x = 3.14159, y = -2.71828, z = 1e-3
coordinates [0.5, -0.25], angle 90 degrees
a/b; c:d | e-f + g*h = i%j & k#l @ m$n ~ o^p
  two  spaces  between  words  here
Gripper    closes    after    a    pause
Tasks, states, actions: the robot learns from demonstrations.
Place the object carefully, then return to the home position.
"""

# User-defined pieces: PaliGemma's location/segmentation tokens and Gemma's
# turn markers are USER_DEFINED pieces in the real vocabulary; "\n" stands in
# for Gemma's whitespace pieces.
USER_DEFINED = ["\n", "<start_of_turn>", "<end_of_turn>", "<loc0000>", "<loc0001>", "<seg000>"]

# The Gemma/PaliGemma trainer and normaliser options that matter for encoding
# (as documented in Hugging Face transformers' GemmaConverter and observed in
# the Gemma tokenizer: BPE, byte_fallback, identity normalisation, no dummy
# prefix, whitespace kept as is).
GEMMA_LIKE = dict(
    model_type="bpe",
    byte_fallback=True,
    normalization_rule_name="identity",
    add_dummy_prefix=False,
    remove_extra_whitespaces=False,
    split_digits=True,
    split_by_unicode_script=True,
    split_by_number=True,
    split_by_whitespace=True,
    treat_whitespace_as_suffix=False,
    allow_whitespace_only_pieces=True,
    pad_id=0,
    eos_id=1,
    bos_id=2,
    unk_id=3,
    pad_piece="<pad>",
    eos_piece="<eos>",
    bos_piece="<bos>",
    unk_piece="<unk>",
    character_coverage=1.0,
    num_threads=1,
    hard_vocab_limit=False,
    minloglevel=2,
)


def train(corpus_path, **options):
    """Trains a model and returns its serialized ModelProto, without the
    temporary paths the trainer records (so that the bytes are the same on
    every run)."""
    with tempfile.TemporaryDirectory() as tmp:
        prefix = os.path.join(tmp, "m")
        spm.SentencePieceTrainer.train(input=corpus_path, model_prefix=prefix, **options)
        proto = model_pb2.ModelProto()
        proto.ParseFromString(pathlib.Path(prefix + ".model").read_bytes())
    proto.trainer_spec.ClearField("input")
    proto.trainer_spec.ClearField("model_prefix")
    return proto.SerializeToString()


def make_models(corpus_path):
    main = train(corpus_path, vocab_size=480, user_defined_symbols=USER_DEFINED, **GEMMA_LIKE)

    # Variant: other normaliser paths, tied scores, UNUSED pieces.
    proto = model_pb2.ModelProto()
    proto.ParseFromString(main)
    proto.normalizer_spec.add_dummy_prefix = True
    proto.normalizer_spec.remove_extra_whitespaces = True
    unused = []
    for p in proto.pieces:
        if p.type == model_pb2.ModelProto.SentencePiece.NORMAL:
            # Scores are -rank in a trained BPE model; rounding to tens makes
            # runs of ten merges tie, so the leftmost rule decides.
            p.score = float(np.floor(p.score / 10.0) * 10.0)
    for p in proto.pieces:
        if p.type == model_pb2.ModelProto.SentencePiece.NORMAL and p.piece in ("he", "ick", "asket", "\u2581pla"):
            p.type = model_pb2.ModelProto.SentencePiece.UNUSED
            unused.append(p.piece)
    assert len(unused) == 4, f"too few pieces to mark unused: {unused}"
    variant = proto.SerializeToString()

    # No byte fallback, dummy prefix as a suffix.
    nobyte_options = dict(GEMMA_LIKE)
    nobyte_options["byte_fallback"] = False
    nobyte = train(corpus_path, vocab_size=150, **nobyte_options)
    proto = model_pb2.ModelProto()
    proto.ParseFromString(nobyte)
    proto.normalizer_spec.add_dummy_prefix = True
    proto.trainer_spec.treat_whitespace_as_suffix = True
    nobyte_suffix = proto.SerializeToString()

    # The same without whitespace escaping (spaces stay " ", which no piece
    # holds) and with extra whitespace removed.
    proto = model_pb2.ModelProto()
    proto.ParseFromString(nobyte)
    proto.normalizer_spec.escape_whitespaces = False
    proto.normalizer_spec.remove_extra_whitespaces = True
    noescape = proto.SerializeToString()

    return {
        "tiny_bpe.model": main,
        "tiny_bpe_variant.model": variant,
        "tiny_bpe_nobyte.model": nobyte_suffix,
        "tiny_bpe_noescape.model": noescape,
    }, unused


# --------------------------------------------------------------------------
# Strings to encode.
# --------------------------------------------------------------------------
ENCODE_TEXTS = [
    "",
    "pick up the black bowl",
    "Pick up the black bowl between the plate and the ramekin",
    "Task: pick up the red cup, State: 128 0 255 17 3;\nAction: ",
    "Task: open the drawer, State: -1 255 255 0 128 127;\nAction: ",
    "0123456789",
    "3.14159 -2.71828 1e-3",
    "1,000,000 and 42%",
    "128 127 126 125 124",
    " ",
    "   ",
    "  leading spaces",
    "trailing spaces   ",
    "  both ends  ",
    "a  b   c    d",
    "\n",
    "\n\n",
    "line one\nline two",
    "tab\there",
    "carriage\r\nreturn",
    "é",
    "café au lait",
    "naïve résumé",
    "→",
    "left → right",
    "日本",
    "日本の ロボット",
    "🤖",
    "😀 robot",
    "👩\u200d👩\u200d👧 family",
    "\u00a0no-break\u00a0space",
    "ideographic\u3000space",
    "\u2581 a literal meta symbol \u2581\u2581",
    "<loc0000>",
    "x<loc0001>y <seg000><seg000>",
    "<start_of_turn>user\nhi<end_of_turn>",
    "<bos> <eos> <pad> <unk> <s>",
    "<0x41> is not a byte",
    "!?.,;:'\"()[]{}<>/\\|@#$%^&*-_=+~`",
    "Put the 2 red blocks (cubes) in box #3!",
    "aaaaaaaaaaaaaaaaaaaa",
    "the the the the the",
    "hex sick casket plan planet",
    "ThE QuIcK BrOwN FoX",
    "nul\x00byte",
    "\x1cseparator\x1f",
]

# Id sequences to decode (besides the encodings above): byte runs that are not
# valid UTF-8, control and unknown pieces, spaces at the start.
def decode_cases(sp):
    def b(byte):
        return sp.piece_to_id(f"<0x{byte:02X}>")

    cases = [
        [],
        [sp.bos_id()],
        [sp.bos_id(), sp.eos_id(), sp.pad_id()],
        [sp.unk_id()],
        [b(0xE6), b(0x97), b(0xA5)],  # 日 from its three bytes
        [b(0xE6), b(0x97)],  # truncated 3-byte sequence
        [b(0xE6), b(0x41)],  # lead byte followed by ASCII
        [b(0x80), b(0xBF)],  # lone continuation bytes
        [b(0xC0), b(0xAF)],  # overlong
        [b(0xED), b(0xA0), b(0x80)],  # surrogate
        [b(0xF4), b(0x90), b(0x80), b(0x80)],  # beyond U+10FFFF
        [b(0xF0), b(0x9F), b(0xA4), b(0x96), b(0xFF)],  # 🤖 then junk
        [b(0xEF), b(0xBF), b(0xBD)],  # a real U+FFFD
        [b(0x41), sp.bos_id(), b(0x42)],
    ]
    for piece in ["\u2581", "\u2581\u2581", "\u2581the", "the", "\u2581pick", "<loc0000>", "\n"]:
        pid = sp.piece_to_id(piece)
        if pid != sp.unk_id():
            cases.append([pid, pid])
            cases.append([sp.bos_id(), pid, b(0x41), pid])
            cases.append([b(0x41), pid])
    return cases


def decode_cases_nobyte(sp):
    cases = [[], [sp.unk_id()], [sp.unk_id(), sp.unk_id()], [sp.bos_id(), sp.unk_id()]]
    for piece in ["\u2581", "\u2581the", "the", "pick\u2581"]:
        pid = sp.piece_to_id(piece)
        if pid != sp.unk_id():
            cases.append([pid, pid])
            cases.append([sp.bos_id(), pid, sp.unk_id(), pid])
    return cases


# --------------------------------------------------------------------------
# pi0.5 / pi0 prompts, exactly as openpi's PaligemmaTokenizer.tokenize.
# --------------------------------------------------------------------------
PI05_CASES = [
    ("pick up the black bowl", [0.0, 0.5, -0.5, 1.0, -1.0], 48),
    ("  Pick_up the\nred cup  ", [-1.0000001, 0.99999, 2.0, -3.0], 48),
    ("open the drawer", [-0.0, 0.0078125, -0.9921875, 0.00390625, -0.00390625, 0.9921875], 64),
    ("close the lid", [float("inf"), float("-inf"), 1e-9, -1e-9, 0.3, -0.7], 64),
    ("_leading underscore_", [0.123, -0.456, 0.789], 48),
    ("\u3000\u00a0spaces\x1c\t", [0.25], 48),
    ("put the bowl on the stove", [], 48),
    ("stack the red block on the blue block and then move the green cube", [0.1] * 8, 24),
    ("fold the towel", [0.2, -0.2], None),  # max_len = exact length
    ("café → 日本 🤖", [0.9, -0.9], 64),
    ("", [0.0], 32),
]

PI0_CASES = [
    ("pick up the black bowl", 48),
    ("  Pick_up the\nred cup  ", 48),
    ("", 8),
    ("stack the red block on the blue block and then move the green cube", 10),
    ("café → 日本", None),
]


def openpi_pi05(sp, prompt, state):
    """openpi's PaligemmaTokenizer.tokenize(prompt, state), step by step."""
    cleaned_text = prompt.strip().replace("_", " ").replace("\n", " ")
    discretized_state = np.digitize(state, bins=np.linspace(-1, 1, 256 + 1)[:-1]) - 1
    state_str = " ".join(map(str, discretized_state))
    full_prompt = f"Task: {cleaned_text}, State: {state_str};\nAction: "
    tokens = sp.encode(full_prompt, add_bos=True)
    return cleaned_text, discretized_state, full_prompt, tokens


def pad_or_truncate(tokens, max_len):
    """openpi's padding and truncation (padding with False, i.e. 0)."""
    n = len(tokens)
    if n < max_len:
        return tokens + [0] * (max_len - n), [True] * n + [False] * (max_len - n), False
    return tokens[:max_len], [True] * max_len, n > max_len


def f32_bits(values):
    return [int(x) for x in np.asarray(values, dtype=np.float32).view(np.uint32)]


def to_json_lines(golden):
    """JSON with one record a line: small, yet readable and diffable."""
    def dump(value):
        return json.dumps(value, ensure_ascii=False)

    parts = []
    for key, value in golden.items():
        if isinstance(value, list):
            body = "[\n" + ",\n".join("  " + dump(x) for x in value) + "\n ]"
        elif isinstance(value, dict) and key == "models":
            body = "{\n" + ",\n".join(f"  {dump(k)}: {dump(v)}" for k, v in value.items()) + "\n }"
        else:
            body = dump(value)
        parts.append(f" {dump(key)}: {body}")
    return "{\n" + ",\n".join(parts) + "\n}\n"


def main():
    OUT.mkdir(parents=True, exist_ok=True)

    # numpy's bins are -1 + i/128 exactly, which the Rust code relies on.
    bins = np.linspace(-1, 1, 256 + 1)[:-1]
    assert all(float(bins[i]) == -1.0 + i / 128.0 for i in range(256))

    with tempfile.TemporaryDirectory() as tmp:
        corpus = os.path.join(tmp, "corpus.txt")
        pathlib.Path(corpus).write_text(TRAINING_TEXT, encoding="utf-8")
        models, unused = make_models(corpus)

    for name, blob in models.items():
        (OUT / name).write_bytes(blob)

    procs = {name: spm.SentencePieceProcessor(model_proto=blob) for name, blob in models.items()}

    golden = {
        "generator": {
            "script": "scripts/pi05_tok_golden.py",
            "python": sys.version.split()[0],
            "sentencepiece": spm.__version__,
            "numpy": np.__version__,
            "training_options": dict(GEMMA_LIKE),
            "user_defined_symbols": USER_DEFINED,
            "variant_unused_pieces": unused,
        },
        "models": {},
        "encode": [],
        "decode": [],
        "pi05": [],
        "pi0": [],
    }

    for name, sp in procs.items():
        golden["models"][name] = {
            "vocab_size": sp.get_piece_size(),
            "bos_id": sp.bos_id(),
            "eos_id": sp.eos_id(),
            "pad_id": sp.pad_id(),
            "unk_id": sp.unk_id(),
            "first_pieces": [sp.id_to_piece(i) for i in range(12)],
        }
        for text in ENCODE_TEXTS:
            ids = sp.encode(text)
            golden["encode"].append(
                {
                    "model": name,
                    "text": text,
                    "ids": ids,
                    "pieces": sp.encode(text, out_type=str),
                    "decoded": sp.decode(ids),
                }
            )
        cases = decode_cases(sp) if sp.piece_to_id("<0x41>") != sp.unk_id() else decode_cases_nobyte(sp)
        for ids in cases:
            golden["decode"].append({"model": name, "ids": ids, "text": sp.decode(ids)})

    sp = procs["tiny_bpe.model"]
    for prompt, state, max_len in PI05_CASES:
        state32 = np.asarray(state, dtype=np.float32)
        cleaned, disc, full, tokens = openpi_pi05(sp, prompt, state32)
        if max_len is None:
            max_len = len(tokens)
        padded, mask, truncated = pad_or_truncate(tokens, max_len)
        golden["pi05"].append(
            {
                "prompt": prompt,
                "state_bits": f32_bits(state32),
                "state_repr": [repr(float(x)) for x in state32],
                "max_len": max_len,
                "cleaned": cleaned,
                "discretized": [int(x) for x in disc],
                "full_prompt": full,
                "tokens": padded,
                "mask": mask,
                "truncated": truncated,
            }
        )

    for prompt, max_len in PI0_CASES:
        cleaned = prompt.strip().replace("_", " ").replace("\n", " ")
        tokens = sp.encode(cleaned, add_bos=True) + sp.encode("\n")
        if max_len is None:
            max_len = len(tokens)
        padded, mask, truncated = pad_or_truncate(tokens, max_len)
        golden["pi0"].append(
            {"prompt": prompt, "max_len": max_len, "tokens": padded, "mask": mask, "truncated": truncated}
        )

    # NaN: numpy puts it in the last bin (255) without a word; the Rust
    # tokenizer refuses it. Recorded so the README's claim can be checked.
    golden["numpy_nan_bin"] = int(np.digitize(np.float32("nan"), bins) - 1)

    text = to_json_lines(golden)
    (OUT / "golden.json").write_text(text, encoding="utf-8")
    for name in list(models) + ["golden.json"]:
        print(f"{name}: {(OUT / name).stat().st_size} bytes")


if __name__ == "__main__":
    main()
