"""The tree generation pipeline (paper section III-A, appendix I).

    classes --size--> level 0 --function--> level 1 .. k --geometry--> level k+1 --> classes (leaves)

Every level below the root is built breadth-first: one LLM request per parent group. Each request runs in
the validator loop of `Grouper.group`:

1. The answer must be a JSON object {"<group>": ["<item>", ...]}; anything else (broken JSON, wrong shape,
   no usable item, a group count outside the requested range) is re-asked with the problem stated, at most
   `max_format_retries` times. A wrong group count that persists is accepted with a warning (the tree is
   still valid); the other problems then end the build with a TreegenError.
2. Item strings are matched to the requested items through `normalize_name` (case, space, `_`/`-`
   variants) and mapped back to the exact class names; items that were not requested are dropped; an item
   placed twice stays in its first group; groups whose names normalise alike are merged; empty groups vanish.
3. Items the answer left out are re-prompted (same stage, only the omitted items, plus the groups so far as
   `existing_groups`) for at most `max_rounds` rounds; items still missing then end the build with a
   TreegenError naming the stage, the parent path and the items.

Group counts follow the number of items: a parent with n items and r levels left below it (the class
level included) asks for about t = round(n ** (1 / r)) groups, the branching that spreads n leaves evenly
over r levels: between max(2, t - 1) and t + 1 groups, where the minimum drops to n // 2 so that no
answer is forced into groups of one item. The geometric level runs K-means with k = t. Where t is 1 the
group passes through as a single child that the LLM still names, so every class sits at the same depth.
This keeps trees compact: the shipped Replica tree (101 classes) has 5 levels and one-hot dimension
sum(n_l) well under the target 26, the ScanNet tree (549 classes) well under 73 (`treegen show`).
"""

from __future__ import annotations

import json
import re
import sys
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from tqdm import tqdm

from treegen import __version__
from treegen.errors import TreegenError
from treegen.llm.base import LLMBackend, LLMRequest
from treegen.llm.cache import Origin, answer_from
from treegen.model import MAX_LEVELS, Group, Leaf, Provenance, Tree, class_list_sha256, validate_tree
from treegen.names import group_key, normalize_name
from treegen.prompts import PromptLibrary
from treegen.redact import redact
from treegen.shapes import ShapeEmbedder, cluster_shapes

STAGES = ("size", "function", "geometry")
DEFAULT_LEVELS = ("size", "function", "function", "geometry")
DEFAULT_SEED = 0
# The model name in the requests (and cache keys) that built the shipped trees: the offline backend's.
DEFAULT_MODEL = "hierslam-offline-v1"
MAX_ROUNDS = 5
MAX_FORMAT_RETRIES = 3

Progress = Callable[[str], None]


def stderr_progress(message: str) -> None:
    """Progress and warnings on stderr (through tqdm, so an active progress bar is not garbled), redacted."""
    tqdm.write(redact(f"treegen build: {message}"), file=sys.stderr)


@dataclass(frozen=True)
class BuildOptions:
    levels: tuple[str, ...] = DEFAULT_LEVELS
    model: str = DEFAULT_MODEL
    seed: int = DEFAULT_SEED
    name: str = "tree"
    temperature: float = 0.0
    max_rounds: int = MAX_ROUNDS
    max_format_retries: int = MAX_FORMAT_RETRIES


@dataclass
class BuildReport:
    """What the validator loop did, and who answered; printed as the build summary."""

    requests: int = 0
    cached: int = 0
    format_retries: int = 0
    reprompts: int = 0
    extras_dropped: int = 0
    duplicates_dropped: int = 0
    groups_merged: int = 0
    count_warnings: int = 0
    origins: Counter[Origin] = field(default_factory=Counter)

    def origin_counts(self) -> str:
        """'curated 45, offline 7': how many answers each backend originally gave."""
        counts = Counter()
        for origin, count in self.origins.items():
            counts[origin.backend] += count
        return ", ".join(f"{backend} {count}" for backend, count in sorted(counts.items()))

    def backend_label(self) -> str:
        """The backend(s) that originally answered: 'offline', 'curated', 'curated+offline', ..."""
        return "+".join(sorted({origin.backend for origin in self.origins})) or "none"


def parse_levels(text: str | Sequence[str]) -> tuple[str, ...]:
    """`size,function,function,geometry` -> a checked tuple: size first, geometry (if any) last, once each."""
    levels = tuple(
        part.strip() for part in (text.split(",") if isinstance(text, str) else text) if part.strip()
    )
    if not levels:
        raise TreegenError("--levels is empty; give e.g. size,function,function,geometry")
    if len(levels) >= MAX_LEVELS:
        raise TreegenError(
            f"--levels: {len(levels)} levels; a tree has at most {MAX_LEVELS - 1} above the classes"
        )
    for index, level in enumerate(levels):
        if level not in STAGES:
            raise TreegenError(
                f"--levels: unknown level {level!r} at position {index + 1}; use {', '.join(STAGES)}"
            )
    if levels[0] != "size" or "size" in levels[1:]:
        raise TreegenError(f"--levels {','.join(levels)}: 'size' must be the first level and appear once")
    if "geometry" in levels[:-1]:
        raise TreegenError(f"--levels {','.join(levels)}: 'geometry' can only be the last level")
    return levels


def target_groups(n_items: int, levels_left: int) -> int:
    """The branching that spreads `n_items` leaves evenly over `levels_left` levels (classes included)."""
    return max(1, round(n_items ** (1.0 / levels_left)))


def group_bounds(n_items: int, levels_left: int) -> tuple[int, int]:
    """(min_groups, max_groups) for splitting `n_items` with `levels_left` levels below (classes included)."""
    target = target_groups(n_items, levels_left)
    if target == 1:
        return 1, 1
    # Never demand groups of fewer than two items on average: such a split would only add chains.
    return max(1, min(max(2, target - 1), n_items // 2)), min(n_items, target + 1)


class AnswerProblem(ValueError):
    """An answer that cannot be used as it is; the message is shown to the model in the retry prompt."""


class GroupCountProblem(AnswerProblem):
    """A usable grouping with fewer or more groups than asked for."""


_CONTROL_OR_SPACE_RUNS = re.compile(r"[\s\x00-\x1f\x7f]+")
_SLASH = re.compile(r"\s*/\s*")


def clean_group_name(name: str) -> str:
    """A group name a tree file accepts: no control characters, no surrounding space, no '/' (the path
    separator: "Tables/Desks" becomes "Tables & Desks")."""
    return _SLASH.sub(" & ", _CONTROL_OR_SPACE_RUNS.sub(" ", name)).strip(" &")


_FENCE = re.compile(r"^```[a-zA-Z]*\s*\n?(.*?)\n?```$", re.DOTALL)


def parse_grouping(text: str) -> list[tuple[str, list[str]]]:
    """Read an answer as (group name, items) pairs in answer order; repeated group names are kept."""
    stripped = text.strip()
    fenced = _FENCE.match(stripped)
    if fenced:  # local models often wrap JSON in a Markdown code block, even in JSON mode
        stripped = fenced.group(1).strip()
    if not stripped:
        raise AnswerProblem("the answer was empty")
    try:
        value = json.loads(stripped, object_pairs_hook=lambda pairs: pairs)
    except json.JSONDecodeError as exc:
        raise AnswerProblem(
            f"it is not valid JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})"
        ) from None
    if not isinstance(value, list) or any(not isinstance(pair, tuple) for pair in value):
        raise AnswerProblem("the top level is not a JSON object of groups")
    pairs: list[tuple[str, list[str]]] = []
    for raw_name, members in value:
        name = clean_group_name(raw_name)
        if not name:
            raise AnswerProblem("a group has an empty name")
        if isinstance(members, str):
            members = [members]
        if not isinstance(members, list) or any(not isinstance(m, str) for m in members):
            raise AnswerProblem(f"the value of group {raw_name!r} is not a list of item strings")
        pairs.append((name, members))
    if not pairs:
        raise AnswerProblem("the answer has no groups")
    return pairs


@dataclass
class GroupingState:
    """Groups built so far for one parent, and the requested items not yet placed."""

    items: tuple[str, ...]
    groups: dict[str, list[str]] = field(default_factory=dict)
    placed: set[str] = field(default_factory=set)

    def pending(self) -> list[str]:
        return [item for item in self.items if item not in self.placed]

    def merge(self, pairs: list[tuple[str, list[str]]], allowed: Sequence[str], report: BuildReport) -> None:
        """Add an answer's items to the groups: only `allowed` items not placed yet, mapped to exact names."""
        by_key = {normalize_name(item): item for item in allowed}
        placed_keys = {normalize_name(item) for item in self.placed}
        group_by_key = {group_key(name): name for name in self.groups}
        for name, members in pairs:
            for member in members:
                item = by_key.get(normalize_name(member))
                if item is None:
                    if normalize_name(member) in placed_keys:
                        report.duplicates_dropped += 1
                    else:
                        report.extras_dropped += 1
                    continue
                if item in self.placed:
                    report.duplicates_dropped += 1
                    continue
                key = group_key(name)
                if key not in group_by_key:
                    group_by_key[key] = name
                    self.groups[name] = []
                elif group_by_key[key] != name:
                    report.groups_merged += 1
                self.groups[group_by_key[key]].append(item)
                self.placed.add(item)
                placed_keys.add(normalize_name(item))

    def ordered_groups(self) -> dict[str, list[str]]:
        """Groups in answer order, items inside a group in request (class list) order."""
        rank = {item: i for i, item in enumerate(self.items)}
        return {
            name: sorted(members, key=rank.__getitem__) for name, members in self.groups.items() if members
        }


class Grouper:
    """Runs one grouping request through the validator loop (see the module docstring)."""

    def __init__(
        self,
        backend: LLMBackend,
        prompts: PromptLibrary,
        options: BuildOptions,
        report: BuildReport,
        progress: Progress,
    ) -> None:
        self.backend = backend
        self.prompts = prompts
        self.options = options
        self.report = report
        self.progress = progress

    def group(self, stage: str, items: Sequence[str], context: dict[str, Any]) -> dict[str, list[str]]:
        where = format_where(stage, context)
        state = GroupingState(tuple(items))
        pairs = self.ask(stage, list(items), context, where, first=True)
        state.merge(pairs, items, self.report)
        requests_before, cached_before = self.report.requests, self.report.cached
        for _ in range(self.options.max_rounds):
            pending = state.pending()
            if not pending:
                break
            self.report.reprompts += 1
            self.progress(
                f"warning: {where}: {len(pending)} item(s) left out ({preview(pending)}); asking again"
            )
            follow_up = dict(context, existing_groups=state.ordered_groups())
            if stage == "geometry":
                follow_up["clusters"] = restrict_clusters(context["clusters"], pending)
            state.merge(self.ask(stage, pending, follow_up, where, first=False), pending, self.report)
        pending = state.pending()
        if pending:
            answers = describe_answers(
                self.report.requests - requests_before, self.report.cached - cached_before
            )
            raise TreegenError(
                f"{where}: {len(pending)} item(s) still missing after {self.options.max_rounds} re-prompts "
                f"({answers}): {preview(pending)}"
            )
        return state.ordered_groups()

    def ask(
        self, stage: str, items: list[str], context: dict[str, Any], where: str, first: bool
    ) -> list[tuple[str, list[str]]]:
        """One request, re-asked while the answer is unusable; returns the parsed (group, items) pairs.

        The first answer for a parent must place some of the items in an allowed number of groups; a
        re-prompt's answer only has to parse (placing nothing just uses up a round).
        """
        if "existing_groups" in context:
            base_prompt = self.prompts.missing_items_prompt(stage, items, context)
        else:
            base_prompt = self.prompts.stage_prompt(stage, items, context)
        prompt = base_prompt
        fallback: tuple[list[tuple[str, list[str]]], GroupCountProblem] | None = None
        attempt = 1
        while True:
            request = LLMRequest(
                stage, prompt, tuple(items), self.options.model, context, self.options.temperature
            )
            answer = answer_from(self.backend, request)
            self.report.requests += 1
            self.report.cached += answer.cached
            self.report.origins[answer.origin] += 1
            try:
                pairs = parse_grouping(answer.text)
                if first:
                    check_places_some(pairs, items)
                    check_group_count(pairs, items, context["min_groups"], context["max_groups"])
                return pairs
            except GroupCountProblem as problem:
                fallback = (pairs, problem)
                last_problem: AnswerProblem = problem
            except AnswerProblem as problem:
                last_problem = problem
            if attempt > self.options.max_format_retries:
                if fallback is not None:
                    # A grouping with an unexpected number of groups still makes a valid tree.
                    self.report.count_warnings += 1
                    self.progress(f"warning: {where}: {fallback[1]}; keeping that answer")
                    return fallback[0]
                raise TreegenError(
                    f"{where}: no usable answer after {attempt} attempts; last problem: {last_problem}"
                )
            self.report.format_retries += 1
            self.progress(f"warning: {where}: answer {attempt} unusable ({last_problem}); asking again")
            prompt = self.prompts.format_retry_prompt(base_prompt, attempt, str(last_problem))
            attempt += 1


def check_places_some(pairs: list[tuple[str, list[str]]], items: Sequence[str]) -> None:
    wanted = {normalize_name(item) for item in items}
    if not any(normalize_name(m) in wanted for _, members in pairs for m in members):
        raise AnswerProblem("none of its group members is one of the listed items")


def check_group_count(
    pairs: list[tuple[str, list[str]]], items: Sequence[str], min_groups: int, max_groups: int
) -> None:
    wanted = {normalize_name(item) for item in items}
    count = len(
        {group_key(name) for name, members in pairs if any(normalize_name(m) in wanted for m in members)}
    )
    if not min_groups <= count <= max_groups:
        asked = (
            f"exactly {min_groups}" if min_groups == max_groups else f"between {min_groups} and {max_groups}"
        )
        raise GroupCountProblem(f"it has {count} groups, but {asked} were asked for")


def restrict_clusters(clusters: dict[str, list[str]], items: Sequence[str]) -> dict[str, list[str]]:
    keep = set(items)
    restricted = {name: [m for m in members if m in keep] for name, members in clusters.items()}
    return {name: members for name, members in restricted.items() if members}


def describe_answers(requests: int, cached: int) -> str:
    """What the re-prompts really did: how many answers the backend gave and how many the cache replayed."""
    if requests == cached:
        return f"all {requests} answers replayed from the response cache; the backend was not asked again"
    if cached == 0:
        return f"{requests} requests, all answered by the backend"
    fresh = requests - cached
    return f"{requests} requests: {cached} answers replayed from the response cache, {fresh} by the backend"


def preview(items: Sequence[str], limit: int = 5) -> str:
    shown = ", ".join(items[:limit])
    return shown + (f", ... ({len(items) - limit} more)" if len(items) > limit else "")


def format_where(stage: str, context: dict[str, Any]) -> str:
    path = context.get("path") or []
    return f"{stage} grouping of {' > '.join(path) if path else 'all classes'}"


def stage_context(stage: str, pending: _Pending, depth: int, levels_left: int, function_depth: int) -> dict:
    """The structured part of a request (the contract with `treegen.llm.offline`)."""
    min_groups, max_groups = group_bounds(len(pending.items), levels_left)
    if stage == "size":
        return {"min_groups": min_groups, "max_groups": max_groups}
    context: dict[str, Any] = {"parent": pending.node.name, "path": list(pending.path)}
    if stage == "function":
        context.update(level=depth, function_depth=function_depth)
    context.update(min_groups=min_groups, max_groups=max_groups)
    return context


def shape_embeddings(embedder: ShapeEmbedder, names: list[str], progress: Progress) -> dict[str, np.ndarray]:
    progress(f"shape embeddings ({embedder.name}) for {len(names)} classes")
    vectors = np.asarray(embedder.embed(names), dtype=np.float64)
    if vectors.ndim != 2 or vectors.shape[0] != len(names) or not np.isfinite(vectors).all():
        raise TreegenError(
            f"shape embedder {embedder.name!r} returned values of shape {vectors.shape}; "
            f"expected finite [{len(names)}, D]"
        )
    return dict(zip(names, vectors, strict=True))


@dataclass
class _Pending:
    """A node whose children are not built yet."""

    node: Group
    items: list[str]
    path: list[str]


def build_tree(
    classes: Sequence[Leaf],
    backend: LLMBackend,
    embedder: ShapeEmbedder | None,
    options: BuildOptions,
    prompts: PromptLibrary | None = None,
    progress: Progress = stderr_progress,
    progress_bars: bool = False,
) -> tuple[Tree, BuildReport]:
    """Build a tree for `classes`; `embedder` is needed when the levels include geometry.

    `progress` receives one line per stage and every validator warning; `progress_bars` adds a tqdm
    bar per level when stderr is a terminal.
    """
    levels = parse_levels(options.levels)
    if len(classes) < 2:
        raise TreegenError(f"a tree needs at least two classes, got {len(classes)}")
    if "geometry" in levels and embedder is None:
        raise TreegenError("the geometry level needs a shape embedder")
    prompts = prompts or PromptLibrary()
    report = BuildReport()
    grouper = Grouper(backend, prompts, options, report, progress)
    leaf_by_name = {leaf.name: leaf for leaf in classes}
    names = [leaf.name for leaf in classes]
    embedding_of = shape_embeddings(embedder, names, progress) if "geometry" in levels else {}

    root = Group(name="root", children=[])
    frontier = [_Pending(root, names, [])]
    function_depth = 0
    for depth, stage in enumerate(levels):
        levels_left = len(levels) - depth + 1
        progress(f"level {depth} ({stage}): {len(frontier)} group(s) to split")
        next_frontier: list[_Pending] = []
        # The bar shows up only on a terminal (disable=None), e.g. while a remote LLM answers.
        bar = tqdm(
            frontier,
            desc=f"level {depth} ({stage})",
            unit="group",
            leave=False,
            file=sys.stderr,
            disable=None if progress_bars else True,
        )
        for pending in bar:
            context = stage_context(stage, pending, depth, levels_left, function_depth)
            if stage == "geometry":
                k = target_groups(len(pending.items), levels_left)
                vectors = np.stack([embedding_of[name] for name in pending.items])
                clusters = cluster_shapes(pending.items, vectors, k, options.seed)
                context["clusters"] = {f"cluster_{i}": list(members) for i, members in enumerate(clusters)}
            groups = grouper.group(stage, pending.items, context)
            for name, members in groups.items():
                child = Group(name=name, children=[])
                pending.node.children.append(child)
                next_frontier.append(_Pending(child, members, [*pending.path, name]))
        frontier = next_frontier
        function_depth += stage == "function"
    for pending in frontier:
        pending.node.children.extend(leaf_by_name[name] for name in pending.items)

    tree = Tree(
        name=options.name,
        levels=[*levels, "class"],
        provenance=Provenance(
            tool_version=__version__,
            class_list_sha256=class_list_sha256(list(classes)),
            prompts_sha256=prompts.used_sha256(),
            llm_backend=report.backend_label(),
            llm_model=options.model,
            seed=options.seed,
            shape_source=embedder.name if "geometry" in levels and embedder is not None else None,
            notes=f"LLM answers by origin: {report.origin_counts()}",
        ),
        classes=list(classes),
        root=root,
    )
    # The whole-tree check: every class exactly once, uniform depth, no empty or same-named sibling groups.
    validate_tree(tree, list(classes), source="built tree")
    return tree, report
