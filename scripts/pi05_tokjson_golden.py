#!/usr/bin/env python3
"""Makes crates/pi05/tests/data/tok/tiny_bpe.tokenizer.json and
tokenizer_json_golden.json: the Hugging Face `tokenizer.json` that LeRobot's
pi05 policy tokenises with (PaliGemma's, made from the SentencePiece model
by transformers' GemmaConverter), here made the same way from the tiny
test model tiny_bpe.model, and the encodings of Hugging Face's own
`tokenizers` library (what `AutoTokenizer` runs) on the texts of
golden.json and on its pi0.5 prompts as LeRobot pads them.

Run once, by hand, in a throwaway virtual environment (never in CI):

    python3 -m venv /tmp/tokenv
    /tmp/tokenv/bin/pip install transformers==4.53.2 tokenizers sentencepiece protobuf
    /tmp/tokenv/bin/python scripts/pi05_tokjson_golden.py
"""

import json
import pathlib
import platform

import sentencepiece
import tokenizers
import transformers
from transformers import GemmaTokenizer, GemmaTokenizerFast
from transformers.convert_slow_tokenizer import GemmaConverter

DATA = pathlib.Path(__file__).resolve().parent.parent / "crates/pi05/tests/data/tok"


def main():
    slow = GemmaTokenizer(vocab_file=str(DATA / "tiny_bpe.model"))
    backend = GemmaConverter(slow).converted()
    fast = GemmaTokenizerFast(tokenizer_object=backend, bos_token="<bos>", eos_token="<eos>",
                              unk_token="<unk>", pad_token="<pad>")
    path = DATA / "tiny_bpe.tokenizer.json"
    fast.backend_tokenizer.save(str(path))
    golden = json.loads((DATA / "golden.json").read_text())
    loaded = tokenizers.Tokenizer.from_file(str(path))
    texts = []
    for e in golden["encode"]:
        if e["model"] != "tiny_bpe.model":
            continue
        plain = loaded.encode(e["text"], add_special_tokens=False).ids
        with_bos = loaded.encode(e["text"], add_special_tokens=True).ids
        texts.append({"text": e["text"], "ids": plain, "ids_with_bos": with_bos,
                      "sentencepiece_ids": e["ids"]})
    pi05 = []
    for p in golden["pi05"]:
        enc = fast(p["full_prompt"], max_length=p["max_len"], truncation=True, padding="max_length",
                   padding_side="right")
        pi05.append({"prompt": p["prompt"], "state_bits": p["state_bits"], "max_len": p["max_len"],
                     "full_prompt": p["full_prompt"], "input_ids": enc["input_ids"],
                     "attention_mask": enc["attention_mask"]})
    out = {
        "generator": {"script": "scripts/pi05_tokjson_golden.py", "python": platform.python_version(),
                      "transformers": transformers.__version__, "tokenizers": tokenizers.__version__,
                      "sentencepiece": sentencepiece.__version__},
        "texts": texts,
        "pi05": pi05,
    }
    (DATA / "tokenizer_json_golden.json").write_text(json.dumps(out, indent=1, ensure_ascii=False) + "\n")
    agree = sum(t["ids"] == t["sentencepiece_ids"] for t in texts)
    print(f"{len(texts)} texts ({agree} equal to sentencepiece's ids), {len(pi05)} pi0.5 prompts")


if __name__ == "__main__":
    main()
