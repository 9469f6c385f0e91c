"""The offline prompt tokenizer: a BPE tokenizer trained, in a fraction of a second, on prompt
text, wrapped as a transformers `PreTrainedTokenizerFast`.

No hub call. `agents.train` builds it from the prompts of the training demonstrations (every
distinct prompt text, its template's words and the words filled into it, plus the lines of
`prompt_encoder.vocab_file` if set) and saves it with the run and in every checkpoint
(tokenizer/): a task's words come with its demonstrations and never need editing `agents/`. A
policy made without data (tests, a config made by hand) falls back to `FALLBACK_CORPUS`.

Pieces are SentencePiece-like (a "▁" marks a word start, as in T5's tokenizer); the
initial alphabet holds every printable ASCII character, so no ASCII text has unknown tokens,
and every corpus word becomes a single token. Digits are split one by one, so any number
(angles) tokenizes. Decoding restores the text exactly for single-spaced, stripped text.
"""

from __future__ import annotations

import os
import re
import string
from typing import Iterable

from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
from transformers import AutoTokenizer, PreTrainedTokenizerBase, PreTrainedTokenizerFast

PAD, EOS, UNK = "<pad>", "</s>", "<unk>"  # ids 0, 1, 2 as in T5

#: The vocabulary of a policy made without training data: the task packs' templates as they were
#: when the vocabulary came from here ({placeholders} are dropped before training), the words
#: substituted into them (quantifiers, angle digits) and the L3 demands. Training does not use it.
FALLBACK_CORPUS: tuple[str, ...] = (
    # RearrangeThenRestore-v1 (+ L3 rotate / stack)
    "Rearrange objects to this setup {scene} and then restore.",
    "Finally rotate {object} {angle} degrees.",
    "Finally stack {object} on {base_object}.",
    # PickInOrderThenRestore-v1 (K targets joined by "then"; + L3 rotation)
    "Put {object} into {container_1} then {container_2}. Finally restore it into its original container.",
    "Finally restore it into its original container and rotate it {angle} degrees.",
    # SweepWithoutExceeding-v1 (+ L3 line-up)
    "Sweep {quantifier} {object} into {bounds} without exceeding {constraint}.",
    "Sweep {quantifier} {object} into {bounds} without exceeding {constraint}, then line them up against {constraint}.",
    "any one two three all",
    "0 1 2 3 4 5 6 7 8 9",
    # further demands of the reference's L3 level
    "twist",
)

_PLACEHOLDER = re.compile(r"\{[^{}]*\}")


def corpus_lines(lines: Iterable[str] = FALLBACK_CORPUS, vocab_file: str | os.PathLike | None = None) -> list[str]:
    """The tokenizer's training text: `lines` (e.g. the training data's prompt texts), then the
    lines of `vocab_file`, with {placeholders} removed and blank lines dropped."""
    lines = list(lines)
    if vocab_file is not None:
        with open(vocab_file) as fh:
            lines += fh.read().splitlines()
    lines = [" ".join(_PLACEHOLDER.sub(" ", line).split()) for line in lines]
    return [line for line in lines if line]


def build_prompt_tokenizer(lines: Iterable[str], max_vocab_size: int = 2000) -> PreTrainedTokenizerFast:
    """Train a BPE tokenizer on `lines` (all words become single tokens while `max_vocab_size`
    allows) and wrap it with T5's special tokens: <pad> = 0, </s> = 1, <unk> = 2."""
    tok = Tokenizer(models.BPE(unk_token=UNK))
    tok.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Metaspace(),
        pre_tokenizers.Punctuation(),
        pre_tokenizers.Digits(individual_digits=True),
    ])
    tok.decoder = decoders.Metaspace()
    alphabet = sorted(set(string.printable) - set(string.whitespace)) + ["▁"]
    trainer = trainers.BpeTrainer(vocab_size=max_vocab_size, min_frequency=1, special_tokens=[PAD, EOS, UNK],
                                  initial_alphabet=alphabet, show_progress=False)
    tok.train_from_iterator(list(lines), trainer)
    return PreTrainedTokenizerFast(tokenizer_object=tok, pad_token=PAD, eos_token=EOS, unk_token=UNK)


def load_tokenizer(path: str | os.PathLike) -> PreTrainedTokenizerBase:
    """A tokenizer saved in a local directory (`save_pretrained`, or a pretrained T5's files)."""
    if not os.path.isdir(path):
        raise FileNotFoundError(f"no tokenizer directory at {path}")
    return AutoTokenizer.from_pretrained(os.fspath(path), local_files_only=True)
