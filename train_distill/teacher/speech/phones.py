"""One phone inventory (ARPABET without stress + ``sil``) and per-engine mappings to it.

Every speech source of the teacher (TTS engines, forced alignment) reports phones in its
own symbol set; :func:`to_arpabet` maps each symbol to one or more inventory phones.

Category decisions (they drive the viseme model, so they are written down here):

* ``ROUNDED``: phones with visible lip rounding/protrusion somewhere in the phone:
  UW UH OW OY AO W, and AW (rounds towards its end). ER and R are left out: their
  rounding is weak and speaker dependent. SH ZH CH JH protrude but do not round; they
  form ``PROTRUDED``.
* ``OPEN_VOWELS``: vowels whose jaw is open at least in their first half:
  AA AE AH AO AW AY. ``MID_VOWELS``: EH ER EY OW OY. ``CLOSE_VOWELS``: IH IY UH UW.
* ``SPREAD``: IY IH EY (spread lips).
* ``SCORED_OPEN_VOWELS`` / ``SCORED_ROUNDED``: the phonetic checks' narrower classes (below).
"""
from __future__ import annotations

from collections import Counter
from typing import Iterable

SIL = "sil"

ARPABET: tuple[str, ...] = (
    "AA", "AE", "AH", "AO", "AW", "AY", "B", "CH", "D", "DH", "EH", "ER", "EY", "F", "G",
    "HH", "IH", "IY", "JH", "K", "L", "M", "N", "NG", "OW", "OY", "P", "R", "S", "SH", "T",
    "TH", "UH", "UW", "V", "W", "Y", "Z", "ZH",
)
INVENTORY: tuple[str, ...] = ARPABET + (SIL,)
_INVENTORY_SET = frozenset(INVENTORY)

VOWELS = frozenset("AA AE AH AO AW AY EH ER EY IH IY OW OY UH UW".split())
OPEN_VOWELS = frozenset("AA AE AH AO AW AY".split())
MID_VOWELS = frozenset("EH ER EY OW OY".split())
CLOSE_VOWELS = frozenset("IH IY UH UW".split())
DIPHTHONGS = frozenset("AW AY EY OW OY".split())
ROUNDED = frozenset("UW UH OW OY AO AW W".split())
SPREAD = frozenset("IY IH EY".split())
BILABIAL = frozenset("P B M".split())
LABIODENTAL = frozenset("F V".split())
DENTAL = frozenset("TH DH".split())
ALVEOLAR = frozenset("T D N S Z L".split())
POSTALVEOLAR = frozenset("SH ZH CH JH".split())
PROTRUDED = POSTALVEOLAR
VELAR = frozenset("K G NG".split())
GLOTTAL = frozenset(["HH"])
LIQUIDS = frozenset("L R".split())
GLIDES = frozenset("W Y".split())
NASALS = frozenset("M N NG".split())
STOPS = frozenset("P B T D K G".split())
FRICATIVES = frozenset("F V TH DH S Z SH ZH HH".split())
AFFRICATES = frozenset("CH JH".split())
CONSONANTS = frozenset(ARPABET) - VOWELS
SILENCE = frozenset([SIL])

#: Labels that mean silence in a phone track from any source (the inventory's ``sil``, HTK-style
#: aligners' ``sp``/``spn``, festival's ``pau``, an empty label), matched case-insensitively by
#: :func:`is_silence_label`; ``SILENCE`` above is the inventory's own category.
SILENCE_LABELS = frozenset({SIL, "sp", "spn", "pau", ""})

# The phonetic checks (teacher metrics, training cues) score a phone at its middle frame, so
# they use narrower classes than the articulation categories above, written out here so a check
# keeps its meaning when a category changes:
#: Open vowels the opening check scores: OPEN_VOWELS less AW and AY, whose jaw closes by their middle.
SCORED_OPEN_VOWELS = frozenset("AA AE AH AO".split())
#: Rounded phones the rounding figure scores: ROUNDED less AO (weak rounding) and AW (rounds only at its end).
SCORED_ROUNDED = frozenset("UW UH OW OY W".split())

ENGINES: tuple[str, ...] = ("piper", "espeak", "flite", "festival", "festival_mrpa", "pocketsphinx")

# --- per-engine tables --------------------------------------------------------------
# Values are space-separated inventory phones; a symbol may expand to several phones
# (syllabic consonants, centring diphthongs), adapters split its duration evenly.

# espeak-ng IPA as piper emits it (after merging diacritics/length into tokens).
PIPER_IPA: dict[str, str] = {
    # vowels
    "ɑ": "AA", "ɑː": "AA", "ɒ": "AA", "ɒː": "AA", "a": "AE", "aː": "AA", "æ": "AE",
    "ʌ": "AH", "ə": "AH", "ɐ": "AH", "ɔ": "AO", "ɔː": "AO",
    "aʊ": "AW", "aɪ": "AY", "ɛ": "EH", "e": "EH", "eː": "EY", "ɛː": "EH",
    "ɜ": "ER", "ɜː": "ER", "ɚ": "ER", "ɝ": "ER", "eɪ": "EY",
    "ɪ": "IH", "ᵻ": "IH", "ɨ": "IH", "i": "IY", "iː": "IY",
    "oʊ": "OW", "o": "OW", "oː": "OW", "əʊ": "OW", "ɔɪ": "OY",
    "ʊ": "UH", "u": "UW", "uː": "UW", "ʉ": "UW", "ʉː": "UW",
    "ɪə": "IY AH", "iə": "IY AH", "eə": "EH", "ɛə": "EH", "ʊə": "UH", "aɪə": "AY AH",
    "aʊə": "AW AH", "ɔɪə": "OY AH",
    # consonants
    "b": "B", "tʃ": "CH", "d": "D", "ð": "DH", "f": "F", "ɡ": "G", "g": "G", "h": "HH",
    "dʒ": "JH", "k": "K", "l": "L", "ɫ": "L", "ɬ": "L", "m": "M", "n": "N", "ŋ": "NG",
    "p": "P", "ɹ": "R", "r": "R", "ɾ": "D", "ɻ": "R", "s": "S", "ʃ": "SH", "t": "T",
    "θ": "TH", "v": "V", "w": "W", "ʍ": "W", "j": "Y", "z": "Z", "ʒ": "ZH",
    "ʔ": "T", "x": "K", "ç": "HH", "ɣ": "G", "β": "V", "ɸ": "F", "ʋ": "V", "ɱ": "M",
    "c": "K", "q": "K", "ɲ": "N", "ʎ": "L", "ɕ": "SH", "ʑ": "ZH", "ʂ": "SH", "ʐ": "ZH",
    "χ": "K", "ʁ": "R", "ɦ": "HH", "y": "UW", "ø": "OW", "œ": "EH", "ɯ": "UW",
    "ɤ": "AH", "ɘ": "AH", "ɵ": "AH", "ɞ": "ER", "ɶ": "AA", "ʏ": "UH", "ɥ": "W", "ɰ": "W",
    # silence and boundaries
    "sil": "sil", "^": "sil", "$": "sil", "_": "sil", ".": "sil", ",": "sil", "?": "sil", "!": "sil",
    ";": "sil", ":": "sil", "—": "sil", "…": "sil", '"': "sil", "(": "sil", ")": "sil",
}

# espeak-ng English phoneme mnemonics (phoneme tables en, en-us, en-rp, en-sc, en-n,
# en-wm, en-wi and the base1 consonants they use), as reported in espeakEVENT_PHONEME.
ESPEAK: dict[str, str] = {
    # vowels
    "@": "AH", "@2": "AH", "@5": "AH", "@#": "AH", "@-": "AH", "@L": "AH L",
    "a": "AE", "a#": "AH", "a2": "AH", "a#2": "AH", "aa": "AE", "a/": "AE",
    "A:": "AA", "A@": "AA", "A#": "AE", "A~": "AA",
    "E": "EH", "E#": "EH", "E2": "EH", "e": "EH", "e#": "EH", "e:": "EY", "e@": "EH",
    "eI": "EY", "i": "IY", "i:": "IY", "i@": "IY AH", "i@3": "IY AH",
    "I": "IH", "I#": "IH", "I2": "IH", "I2#": "IH", "IR": "IH R",
    "0": "AA", "0#": "AA", "02": "AA", "O": "AO", "O2": "AO", "O:": "AO", "O@": "AO",
    "o@": "AO", "o:": "OW", "o": "OW", "O~": "AO", "OI": "OY", "oU": "OW", "oU#": "OW",
    "u:": "UW", "u": "UW", "U": "UH", "U@": "UH", "V": "AH", "VR": "AH R",
    "3": "ER", "3:": "ER", "aI": "AY", "aI2": "AY", "aI@": "AY AH", "aI3": "AY ER",
    "aU": "AW", "aU@": "AW AH",
    # consonants
    "p": "P", "b": "B", "t": "T", "d": "D", "k": "K", "g": "G", "m": "M", "n": "N",
    "N": "NG", "f": "F", "v": "V", "T": "TH", "D": "DH", "s": "S", "z": "Z", "S": "SH",
    "Z": "ZH", "h": "HH", "tS": "CH", "dZ": "JH", "l": "L", "r": "R", "w": "W", "j": "Y",
    "t#": "T", "d#": "D", "t2": "T", "z#": "Z", "z/2": "Z", "w#": "W", "r-": "R",
    "r/": "R", "l/": "L", "l/2": "L", "l/3": "L", "L": "L", "n-": "N", "m-": "M",
    "N-": "NG", "l-": "L", "?": "T", "x": "K", "C": "HH", "R": "R", "R2": "R", "R3": "R",
    "n^": "N", "l^": "L", "J": "Y", "c": "K", "Q": "G", "hw": "W", "W": "W",
    # pauses
    "_": "sil", "_:": "sil", "_!": "sil", "_|": "sil", "_::": "sil", "_^_": "sil",
    "_;_": "sil", "||": "sil", "_X1": "sil",
}

# flite's cmulex phoneset; festival's radio phoneset (kal_diphone) is the same set.
FLITE: dict[str, str] = {
    "aa": "AA", "ae": "AE", "ah": "AH", "ao": "AO", "aw": "AW", "ax": "AH", "axr": "ER",
    "ay": "AY", "b": "B", "ch": "CH", "d": "D", "dh": "DH", "dx": "D", "eh": "EH",
    "el": "AH L", "em": "AH M", "en": "AH N", "er": "ER", "ey": "EY", "f": "F", "g": "G",
    "hh": "HH", "hv": "HH", "ih": "IH", "ix": "IH", "iy": "IY", "jh": "JH", "k": "K",
    "l": "L", "m": "M", "n": "N", "nx": "N", "ng": "NG", "ow": "OW", "oy": "OY", "p": "P",
    "r": "R", "s": "S", "sh": "SH", "t": "T", "th": "TH", "uh": "UH", "uw": "UW",
    "v": "V", "w": "W", "y": "Y", "z": "Z", "zh": "ZH",
    "pau": "sil", "h#": "sil", "brth": "sil", "#": "sil", "sil": "sil",
}
FESTIVAL: dict[str, str] = dict(FLITE)

# festival's mrpa phoneset (British diphone voices such as rab_diphone).
FESTIVAL_MRPA: dict[str, str] = {
    "a": "AE", "aa": "AA", "ai": "AY", "au": "AW", "b": "B", "ch": "CH", "d": "D",
    "dh": "DH", "e": "EH", "e@": "EH", "ei": "EY", "f": "F", "g": "G", "h": "HH",
    "i": "IH", "i@": "IY AH", "ii": "IY", "jh": "JH", "k": "K", "l": "L", "m": "M",
    "n": "N", "ng": "NG", "o": "AA", "oi": "OY", "oo": "AO", "ou": "OW", "p": "P",
    "r": "R", "s": "S", "sh": "SH", "t": "T", "th": "TH", "u": "UH", "u@": "UH",
    "uh": "AH", "uu": "UW", "v": "V", "w": "W", "y": "Y", "z": "Z", "zh": "ZH",
    "@": "AH", "@@": "ER", "#": "sil", "pau": "sil",
}

# pocketsphinx en-us: ARPABET + SIL and filler/noise phones.
POCKETSPHINX: dict[str, str] = {p: p for p in ARPABET}
POCKETSPHINX.update({"SIL": "sil", "+NSN+": "sil", "+SPN+": "sil", "+BREATH+": "sil",
                     "+NOISE+": "sil", "+COUGH+": "sil", "+UM+": "sil", "+UH+": "sil"})

TABLES: dict[str, dict[str, str]] = {
    "piper": PIPER_IPA,
    "espeak": ESPEAK,
    "flite": FLITE,
    "festival": FESTIVAL,
    "festival_mrpa": FESTIVAL_MRPA,
    "pocketsphinx": POCKETSPHINX,
}

#: Symbols that no table knew, counted per (engine, symbol) over the process lifetime.
unknown_symbols: Counter = Counter()


def is_silence_label(label: str) -> bool:
    """True for a label that means silence or a pause (:data:`SILENCE_LABELS`, any case)."""
    return label in SILENCE_LABELS or label.lower() in SILENCE_LABELS


def is_phone(p: str) -> bool:
    """True if ``p`` belongs to the inventory."""
    return p in _INVENTORY_SET


def _nearest(engine: str, symbol: str) -> list[str] | None:
    """Best-effort guess for a symbol missing from the table (modifiers stripped)."""
    table = TABLES[engine]
    s = symbol.strip()
    if not s:
        return [SIL]
    candidates = [
        s.lower(), s.upper(),
        s.rstrip("0123456789"),  # stress digits (ARPABET AH0, espeak @2)
        s.rstrip("#/-:~0123456789"),  # espeak variant marks
        "".join(c for c in s if c.isalpha() or c in "@"),  # drop IPA diacritics
    ]
    for c in candidates:
        if c in table:
            return table[c].split()
        if c.upper() in _INVENTORY_SET and c.upper() != "SIL":
            return [c.upper()]
    if s[0] in table:  # first character carries the place/manner most of the time
        return table[s[0]].split()
    return None


def to_arpabet(engine: str, symbol: str, unknown: Counter | None = None) -> list[str]:
    """Map one engine symbol to inventory phones (usually one, sometimes two).

    Symbols not in the engine's table are mapped to the nearest known symbol (stress
    digits and variant marks stripped) or to ``sil``; either way they are counted in
    ``unknown`` (if given) and in the module-wide :data:`unknown_symbols`. Never raises
    for an unknown symbol; raises ``KeyError`` only for an unknown engine name.
    """
    if engine not in TABLES:
        raise KeyError(f"unknown phone-set engine {engine!r}; known: {', '.join(TABLES)}")
    hit = TABLES[engine].get(symbol)
    if hit is not None:
        return hit.split()
    unknown_symbols[(engine, symbol)] += 1
    if unknown is not None:
        unknown[symbol] += 1
    guess = _nearest(engine, symbol)
    return guess if guess else [SIL]


def map_segments(engine: str, segments: Iterable[tuple[str, float, float]],
                 unknown: Counter | None = None) -> list[tuple[str, float, float]]:
    """Map ``(symbol, start, end)`` segments to inventory phones.

    A symbol that expands to several phones has its duration split evenly; adjacent
    ``sil`` segments are merged.
    """
    out: list[tuple[str, float, float]] = []
    for sym, start, end in segments:
        phones = to_arpabet(engine, sym, unknown)
        step = (end - start) / len(phones)
        for k, p in enumerate(phones):
            out.append((p, start + k * step, start + (k + 1) * step))
    return merge_silences(out)


def merge_silences(segments: list[tuple[str, float, float]]) -> list[tuple[str, float, float]]:
    """Merge runs of adjacent ``sil`` segments into one."""
    out: list[tuple[str, float, float]] = []
    for p, s, e in segments:
        if out and p == SIL and out[-1][0] == SIL:
            out[-1] = (SIL, out[-1][1], e)
        else:
            out.append((p, s, e))
    return out
