"""Typical facts about indoor object classes: size, function and a primitive shape with dimensions.

The offline backend and the proxy shape embeddings answer from this knowledge instead of a language
model. It has two parts:

* a hand-written table (`treegen/data/class_knowledge.tsv`) with one row per class name: size bucket,
  fine function category, primitive shape and typical dimensions in metres (width, depth, height).
  It covers every Replica and ScanNet class shipped in `classes/` plus common extra nouns;
* rules for names the table has never seen, tried in this order (the first that answers wins, and
  `ClassFacts.source` says which one it was):

  1. ``table``: the normalised name is a table row (see `normalise_name`);
  2. ``rule:synonym``: a known synonym or dataset misspelling (`SYNONYMS`);
  3. ``rule:plural``: the singular of the last word ("bookshelves" -> "bookshelf");
  4. ``rule:joined``: the words written as one ("night stand" -> "nightstand");
  5. ``rule:of-phrase``: "A of B" answers as B, else as A ("pile of towels" -> "towel");
  6. ``rule:head-noun``: the longest known tail of the words, English compounds put the head last
     ("big kitchen counter" -> "kitchen counter", "floor mat" -> "mat");
  7. ``rule:word``: any other word of the name, right to left ("lamp base" -> "lamp");
  8. ``rule:compound``: a known noun of 4+ letters that ends a word ("footbench" -> "bench");
  9. ``rule:keyword``: a known stem inside a word (`KEYWORDS`, "sofabed" -> "sofa");
  10. ``default``: `DEFAULT_FACTS` (a medium-sized box of function "Other objects").

Vocabulary: five size buckets ordered by size (`SIZE_BUCKETS`), 15 coarse function categories each with
2-4 fine ones (`FUNCTION_CATEGORIES`, ids "<coarse>.<fine>"), and the primitive shapes that
`treegen.shapes` can build (`PRIMITIVES`).
"""

from __future__ import annotations

import math
import re
import unicodedata
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from functools import cache
from importlib import resources
from pathlib import Path

from treegen.errors import TreegenError


@dataclass(frozen=True)
class SizeBucket:
    id: str
    display: str  # "Small-medium"
    camel: str  # "SmallMedium", used in group names
    upper_m: float  # typical largest dimension below this (metres); the last bucket has no bound


SIZE_BUCKETS: tuple[SizeBucket, ...] = (
    SizeBucket("small", "Small", "Small", 0.3),
    SizeBucket("small_medium", "Small-medium", "SmallMedium", 0.7),
    SizeBucket("medium", "Medium", "Medium", 1.4),
    SizeBucket("large", "Large", "Large", 3.0),
    SizeBucket("extra_large", "Extra large", "ExtraLarge", math.inf),
)
SIZE_RANK: dict[str, int] = {bucket.id: rank for rank, bucket in enumerate(SIZE_BUCKETS)}


@dataclass(frozen=True)
class FunctionCategory:
    id: str  # "furniture" (coarse) or "furniture.seating" (fine)
    display: str  # "Tables and counters"
    short: str  # "Tables": the category's word when a group name joins two categories
    parent: str | None  # the coarse id of a fine category, None for a coarse one
    order: int  # position in the vocabulary

    @property
    def camel(self) -> str:
        """CamelCase display name, for group names: "Tables and counters" -> "TablesAndCounters"."""
        return camel_case(self.display)


# Coarse categories with their fine ones: (id, display name, short name).
_VOCABULARY: tuple[tuple[tuple[str, str, str], tuple[tuple[str, str, str], ...]], ...] = (
    (("structure", "Structure", "Structure"), (
        ("surface", "Surfaces", "Surfaces"),
        ("opening", "Doors and windows", "Openings"),
        ("element", "Architectural elements", "Architecture"))),
    (("utility", "Building services", "Utilities"), (
        ("electrical", "Electrical and safety", "Electrical"),
        ("plumbing", "Plumbing and heating", "Plumbing"))),
    (("furniture", "Furniture", "Furniture"), (
        ("seating", "Seating", "Seating"),
        ("table", "Tables and counters", "Tables"),
        ("bed", "Bedroom furniture", "Bedroom"),
        ("storage", "Storage furniture", "Storage"))),
    (("container", "Containers", "Containers"), (
        ("box", "Boxes and bins", "Boxes"),
        ("bag", "Bags and cases", "Bags"))),
    (("textile", "Soft furnishings", "Textiles"), (
        ("bedding", "Bedding and cushions", "Bedding"),
        ("covering", "Curtains and rugs", "Coverings"),
        ("linen", "Towels and linens", "Linens"))),
    (("apparel", "Clothing", "Clothing"), (
        ("clothing", "Garments", "Garments"),
        ("accessory", "Shoes and accessories", "Accessories"))),
    (("lighting", "Lighting", "Lighting"), (
        ("lamp", "Lamps", "Lamps"),
        ("fixture", "Light fixtures", "Lights"))),
    (("decor", "Decor", "Decor"), (
        ("art", "Pictures and mirrors", "Pictures"),
        ("plant", "Plants and vases", "Plants"),
        ("ornament", "Ornaments", "Ornaments"))),
    (("kitchen", "Kitchen", "Kitchen"), (
        ("appliance", "Kitchen appliances", "KitchenAppliances"),
        ("ware", "Kitchenware", "Kitchenware"),
        ("food", "Food and drinks", "Food"))),
    (("bathroom", "Bathroom", "Bathroom"), (
        ("fixture", "Bathroom fixtures", "Sanitary"),
        ("toiletry", "Toiletries", "Toiletries"))),
    (("household", "Household", "Household"), (
        ("cleaning", "Cleaning and laundry", "Cleaning"),
        ("tool", "Tools and equipment", "Tools"))),
    (("electronics", "Electronics", "Electronics"), (
        ("computing", "Computing", "Computing"),
        ("media", "Audio and video", "Media"),
        ("appliance", "Household appliances", "HomeAppliances"))),
    (("office", "Office", "Office"), (
        ("paper", "Books and stationery", "Stationery"),
        ("board", "Boards and signs", "Boards"))),
    (("leisure", "Leisure", "Leisure"), (
        ("sport", "Sports and exercise", "Sports"),
        ("toy", "Toys and hobbies", "Toys"),
        ("music", "Musical instruments", "Music"))),
    (("misc", "Miscellaneous", "Misc"), (
        ("other", "Other objects", "Other"),)),
)


def _build_categories() -> dict[str, FunctionCategory]:
    categories: dict[str, FunctionCategory] = {}
    for (coarse_id, coarse_display, coarse_short), fines in _VOCABULARY:
        coarse = FunctionCategory(coarse_id, coarse_display, coarse_short, None, len(categories))
        categories[coarse_id] = coarse
        for fine_id, fine_display, fine_short in fines:
            full = f"{coarse_id}.{fine_id}"
            categories[full] = FunctionCategory(full, fine_display, fine_short, coarse_id, len(categories))
    return categories


FUNCTION_CATEGORIES: dict[str, FunctionCategory] = _build_categories()
COARSE_FUNCTIONS: tuple[str, ...] = tuple(c.id for c in FUNCTION_CATEGORIES.values() if c.parent is None)
FINE_FUNCTIONS: tuple[str, ...] = tuple(c.id for c in FUNCTION_CATEGORIES.values() if c.parent is not None)

# Coarse categories whose members sit well together when a small category has to join another one.
RELATED_COARSE_FUNCTIONS: frozenset[frozenset[str]] = frozenset(frozenset(pair) for pair in (
    ("structure", "utility"), ("structure", "furniture"), ("furniture", "container"),
    ("furniture", "textile"), ("container", "household"), ("textile", "apparel"), ("textile", "bathroom"),
    ("apparel", "leisure"), ("lighting", "decor"), ("lighting", "electronics"), ("decor", "leisure"),
    ("kitchen", "household"), ("kitchen", "container"), ("bathroom", "household"), ("electronics", "office"),
    ("office", "leisure"),
))

# Primitive proxy shapes (built by `treegen.shapes`): box and panel are cuboids (a panel is thin),
# frame is a table-like top on legs, chair a seat with back and legs, shell an open-top box, soft a
# rounded cushion-like box, sheet a thin wavy slab (cloth), stepped a staircase, irregular a bumpy blob.
PRIMITIVES: tuple[str, ...] = (
    "box", "panel", "cylinder", "sphere", "cone", "torus", "frame", "chair", "shell", "soft", "sheet",
    "stepped", "irregular",
)

# Synonyms and spelling variants that the other rules would miss or get wrong ("staircase" would end in
# "case"), mapped to table rows.
SYNONYMS: dict[str, str] = {
    "television": "tv",
    "telly": "tv",
    "tv set": "tv",
    "fridge": "refrigerator",
    "refridgerator": "refrigerator",  # NYU40 spelling
    "freezer": "refrigerator",
    "credenza": "cabinet",
    "hutch": "cabinet",
    "shelving": "shelf",
    "wastebasket": "trash can",
    "dustbin": "trash can",
    "trashcan": "trash can",
    "garbage can": "trash can",
    "bedside table": "nightstand",
    "loveseat": "sofa",
    "settee": "sofa",
    "lavatory": "toilet",
    "wc": "toilet",
    "basin": "sink",
    "drape": "curtain",
    "drapes": "curtain",
    "quilt": "comforter",
    "cell phone": "phone",
    "cellphone": "phone",
    "mobile phone": "phone",
    "smartphone": "phone",
    "computer": "desktop computer",
    "pc": "desktop computer",
    "armoire": "wardrobe",
    "bureau": "dresser",
    "chest of drawers": "dresser",
    "staircase": "stairs",
    "stairway": "stairs",
}

# Stems found inside otherwise unknown words ("sofabed", "nightlamps"): checked in this order, after
# every rule that looks at whole words, so they only decide when nothing else could.
KEYWORDS: tuple[tuple[str, str], ...] = (
    ("lamp", "lamp"),
    ("light", "light"),
    ("chair", "chair"),
    ("sofa", "sofa"),
    ("table", "table"),
    ("desk", "desk"),
    ("shelf", "shelf"),
    ("shelv", "shelf"),
    ("cabinet", "cabinet"),
    ("drawer", "drawer"),
    ("door", "door"),
    ("window", "window"),
    ("curtain", "curtain"),
    ("pillow", "pillow"),
    ("towel", "towel"),
    ("bottle", "bottle"),
    ("box", "box"),
    ("bag", "bag"),
    ("basket", "basket"),
    ("board", "board"),
    ("plant", "plant"),
    ("picture", "picture"),
    ("shoe", "shoe"),
    ("cloth", "clothing"),
    ("bed", "bed"),
)

_WORD_SPLIT = re.compile(r"[\s_\-/.,;:]+")
_NUMBER_SUFFIX = re.compile(r"#\d+$")


def normalise_name(name: str) -> str:
    """The lookup key of a class name: NFKC, casefolded, `_ - / . , ; :` and whitespace runs -> one space.

    A trailing `#<id>` (the disambiguator `classes/derive.py` may add) and parenthesised remarks are
    dropped: "Kitchen_Counter" and "kitchen-counter (left)" both become "kitchen counter".
    """
    text = unicodedata.normalize("NFKC", name).casefold().strip()
    text = _NUMBER_SUFFIX.sub("", text)
    text = _drop_parenthesised(text)
    return " ".join(part for part in _WORD_SPLIT.split(text) if part)


def _drop_parenthesised(text: str) -> str:
    """Each `(...)` (from a `(` to the next `)`) replaced by a space, in linear time (the regex
    `\\([^)]*\\)` takes quadratic time on a name of many unclosed `(`)."""
    parts: list[str] = []
    start = 0
    while (opening := text.find("(", start)) != -1 and (closing := text.find(")", opening)) != -1:
        parts += [text[start:opening], " "]
        start = closing + 1
    return "".join(parts) + text[start:]


def symmetry_axis(dims: tuple[float, float, float]) -> int:
    """Axis (0 width, 1 depth, 2 height) of a round shape: the dimension whose other two are most alike.

    (2.0, 0.05, 0.05) -> 0 (a horizontal rod), (0.3, 0.05, 0.3) -> 1 (a wall clock), (0.08, 0.08, 0.1) -> 2
    (a cup). Ties go to the height.
    """

    def mismatch(axis: int) -> float:
        a, b = (dims[i] for i in range(3) if i != axis)
        return abs(math.log(a / b))

    return min((2, 0, 1), key=mismatch)


def camel_case(text: str) -> str:
    """ "Tables and counters" -> "TablesAndCounters" (alphanumeric words, each capitalised)."""
    return "".join(word[:1].upper() + word[1:] for word in re.findall(r"[A-Za-z0-9]+", text))


@dataclass(frozen=True)
class ClassFacts:
    """What the knowledge base believes about one class name."""

    name: str  # the name as asked
    key: str  # the table row that answered ("" for the default)
    size: str  # size bucket id, see SIZE_BUCKETS
    function: str  # fine function category id, e.g. "furniture.seating"
    primitive: str  # see PRIMITIVES
    dims: tuple[float, float, float]  # typical width, depth, height in metres
    source: str  # "table", "rule:<which>" or "default"

    @property
    def size_rank(self) -> int:
        """0 for the smallest bucket, 4 for the largest."""
        return SIZE_RANK[self.size]

    @property
    def extent(self) -> float:
        """Typical largest dimension in metres."""
        return max(self.dims)

    @property
    def volume(self) -> float:
        """Volume of the typical bounding box in cubic metres."""
        w, d, h = self.dims
        return w * d * h

    @property
    def function_coarse(self) -> str:
        return FUNCTION_CATEGORIES[self.function].parent or self.function


@dataclass(frozen=True)
class _Row:
    size: str
    function: str
    primitive: str
    dims: tuple[float, float, float]


DEFAULT_FACTS = _Row("medium", "misc.other", "box", (0.5, 0.5, 0.5))
_DEFAULT_TABLE = "class_knowledge.tsv"
_MIN_COMPOUND_PART = 4  # shorter nouns ("bin", "bed") hide inside too many unrelated words


def _parse_dims(text: str) -> tuple[float, float, float] | None:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        return None
    if len(values) != 3 or not all(math.isfinite(v) and v > 0 for v in values):
        return None
    return values  # type: ignore[return-value]


def parse_table(text: str, source: str) -> dict[str, _Row]:
    """Rows of a knowledge table: `name<TAB>size<TAB>function<TAB>primitive<TAB>w,d,h` per line.

    Blank lines and lines starting with `#` are ignored. Errors name `source` and the line number.
    """
    rows: dict[str, _Row] = {}
    first_line: dict[str, int] = {}
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        where = f"{source}, line {number}"
        fields = line.rstrip("\r").split("\t")
        if len(fields) != 5:
            raise TreegenError(f"{where}: expected 5 tab-separated fields (name, size, function, primitive, "
                               f"w,d,h), found {len(fields)}")
        name, size, function, primitive, dims_text = (f.strip() for f in fields)
        key = normalise_name(name)
        if not key:
            raise TreegenError(f"{where}: empty class name")
        if size not in SIZE_RANK:
            raise TreegenError(f"{where}: unknown size bucket {size!r} (one of {', '.join(SIZE_RANK)})")
        if function not in FINE_FUNCTIONS:
            raise TreegenError(f"{where}: unknown function category {function!r} (a fine category such as "
                               f"'furniture.seating'; see treegen.knowledge.FINE_FUNCTIONS)")
        if primitive not in PRIMITIVES:
            raise TreegenError(f"{where}: unknown primitive {primitive!r} (one of {', '.join(PRIMITIVES)})")
        dims = _parse_dims(dims_text)
        if dims is None:
            raise TreegenError(f"{where}: dimensions must be three positive numbers 'w,d,h' in metres, "
                               f"got {dims_text!r}")
        if key in rows:
            raise TreegenError(f"{where}: class {key!r} is already defined on line {first_line[key]}")
        rows[key] = _Row(size, function, primitive, dims)
        first_line[key] = number
    return rows


def _singular_candidates(word: str) -> Iterator[str]:
    if len(word) <= 3:
        return
    if word.endswith("ies"):
        yield word[:-3] + "y"
    if word.endswith("ves"):
        yield word[:-3] + "f"
        yield word[:-3] + "fe"
    if word.endswith("es"):
        yield word[:-2]
    if word.endswith("s") and not word.endswith("ss"):
        yield word[:-1]


class KnowledgeBase:
    """A knowledge table plus the rules for unknown names (module docstring). Lookups are memoised."""

    def __init__(self, rows: dict[str, _Row]) -> None:
        unknown_targets = sorted(t for t in SYNONYMS.values() if t not in rows)
        if unknown_targets:
            raise TreegenError(f"knowledge table lacks the synonym targets {', '.join(unknown_targets)}")
        self._rows = rows
        self._compound_keys = frozenset(k for k in rows if " " not in k and len(k) >= _MIN_COMPOUND_PART)
        self._longest_compound = max(map(len, self._compound_keys), default=0)
        # No phrase with more letters than this can be a row, a synonym or a plural of one (a plural adds
        # at most 2 letters: "ies" for "y"); longer phrases are never built, so a lookup takes time linear
        # in the name.
        self._max_letters = max(map(len, [*rows, *SYNONYMS]), default=0) + 2
        self._memo: dict[str, ClassFacts] = {}
        self._direct_memo: dict[str, tuple[str, str] | None] = {}

    @classmethod
    def load(cls, *paths: str | Path) -> KnowledgeBase:
        """The shipped table, then each extra table in `paths` (a later row for the same name wins)."""
        rows = dict(_shipped_rows())
        for path in paths:
            path = Path(path)
            try:
                text = path.read_bytes().decode("utf-8")
            except OSError as exc:
                raise TreegenError(f"cannot read knowledge table {path}: {exc.strerror}") from None
            except UnicodeDecodeError as exc:
                raise TreegenError(f"knowledge table {path} is not UTF-8 (byte {exc.start})") from None
            rows.update(parse_table(text, str(path)))
        return cls(rows)

    def keys(self) -> Iterable[str]:
        """The normalised names of all table rows."""
        return self._rows.keys()

    def lookup(self, name: str) -> ClassFacts:
        """Facts for `name`, from the table or the first rule that knows it (see the module docstring)."""
        key = normalise_name(name)
        facts = self._memo.get(key)
        if facts is None:
            facts = self._resolve(key)
            self._memo[key] = facts
        return facts if facts.name == name else _renamed(facts, name)

    def _facts(self, key: str, row_key: str, source: str) -> ClassFacts:
        row = self._rows[row_key]
        return ClassFacts(key, row_key, row.size, row.function, row.primitive, row.dims, source)

    def _direct(self, key: str) -> tuple[str, str] | None:
        """(row key, rule) when `key` is a row, a synonym, a plural or a split compound of one."""
        if key in self._direct_memo:
            return self._direct_memo[key]
        found = self._direct_uncached(key)
        self._direct_memo[key] = found
        return found

    def _direct_uncached(self, key: str) -> tuple[str, str] | None:
        if len(key) - key.count(" ") > self._max_letters:
            return None
        if key in self._rows:
            return key, "table"
        if key in SYNONYMS:
            return SYNONYMS[key], "rule:synonym"
        head, _, last = key.rpartition(" ")
        for singular in _singular_candidates(last):
            candidate = f"{head} {singular}" if head else singular
            if candidate in self._rows:
                return candidate, "rule:plural"
            if candidate in SYNONYMS:
                return SYNONYMS[candidate], "rule:plural"
        joined = key.replace(" ", "")
        if joined != key and joined in self._rows:
            return joined, "rule:joined"
        return None

    def _resolve(self, key: str) -> ClassFacts:
        found = self._direct(key)
        if found is not None:
            return self._facts(key, found[0], found[1])
        words = key.split(" ")
        if "of" in words[1:-1]:
            split = words.index("of", 1)
            for part in (" ".join(words[split + 1 :]), " ".join(words[:split])):
                found = self._direct(part) or self._head_noun(part.split(" "))
                if found is not None:
                    return self._facts(key, found[0], "rule:of-phrase")
        found = self._head_noun(words)
        if found is not None:
            return self._facts(key, found[0], "rule:head-noun")
        for phrase in _inner_phrases(words, self._max_letters):
            found = self._direct(phrase)
            if found is not None:
                return self._facts(key, found[0], "rule:word")
        for word in reversed(words):
            first = max(1, len(word) - self._longest_compound)  # longer tails are no compound key
            for start in range(first, len(word) - _MIN_COMPOUND_PART + 1):
                if word[start:] in self._compound_keys:
                    return self._facts(key, word[start:], "rule:compound")
        for word in reversed(words):
            for stem, row_key in KEYWORDS:
                if stem in word:
                    return self._facts(key, row_key, "rule:keyword")
        row = DEFAULT_FACTS
        return ClassFacts(key, "", row.size, row.function, row.primitive, row.dims, "default")

    def _head_noun(self, words: list[str]) -> tuple[str, str] | None:
        """The longest proper tail of `words` that `_direct` knows."""
        letters = _letters_before(words)
        for start in range(1, len(words)):
            if letters[-1] - letters[start] > self._max_letters:
                continue
            found = self._direct(" ".join(words[start:]))
            if found is not None:
                return found
        return None


def _letters_before(words: list[str]) -> list[int]:
    """Prefix sums: entry i is the number of letters in words[:i]."""
    sums = [0]
    for word in words:
        sums.append(sums[-1] + len(word))
    return sums


def _inner_phrases(words: list[str], max_letters: int) -> Iterator[str]:
    """Runs of words that do not end the name, of at most `max_letters` letters: longest first, then
    rightmost first."""
    letters = _letters_before(words)
    for length in range(min(len(words) - 1, max_letters), 0, -1):
        for start in range(len(words) - 1 - length, -1, -1):
            if letters[start + length] - letters[start] <= max_letters:
                yield " ".join(words[start : start + length])


def _renamed(facts: ClassFacts, name: str) -> ClassFacts:
    return ClassFacts(name, facts.key, facts.size, facts.function, facts.primitive, facts.dims, facts.source)


@cache
def _shipped_rows() -> dict[str, _Row]:
    resource = resources.files("treegen") / "data" / _DEFAULT_TABLE
    return parse_table(resource.read_text(encoding="utf-8"), f"treegen/data/{_DEFAULT_TABLE}")


@cache
def default_knowledge() -> KnowledgeBase:
    """The knowledge base of the shipped table (loaded once)."""
    return KnowledgeBase(dict(_shipped_rows()))


def lookup(name: str) -> ClassFacts:
    """Facts for `name` from the shipped knowledge base."""
    return default_knowledge().lookup(name)
