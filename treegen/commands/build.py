"""`treegen build`: run the generation pipeline on a class list and write the tree."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from treegen.atomic import atomic_write_text
from treegen.classlist import load_class_list
from treegen.errors import TreegenError
from treegen.llm.base import LLMBackend
from treegen.llm.cache import ResponseCache
from treegen.model import Tree
from treegen.outputs import add_overwrite_option, check_output
from treegen.pipeline import (
    DEFAULT_LEVELS,
    DEFAULT_MODEL,
    DEFAULT_SEED,
    BuildOptions,
    BuildReport,
    ShapeEmbedder,
    build_tree,
    parse_levels,
    stderr_progress,
)
from treegen.resources import default_cache_dir
from treegen.stats import tree_stats

DESCRIPTION = """\
Build a semantic class tree: size grouping, function grouping, a geometric level (shape embeddings
clustered with K-means, named by the LLM), then the classes. Every LLM answer runs through a validator
(missing items re-prompted, extras and duplicates dropped) and the result is checked as a whole.

Backends (--llm):
  replay   answers only from the response cache (default: the shipped cache that built the shipped
           trees, so `treegen build --classes classes/replica.txt -o X` reproduces trees/replica_v2.json).
  offline  a deterministic built-in backend; no network, works for any class list.
  openai   any OpenAI-compatible server (--base-url; OpenAI, vLLM, Ollama, llama.cpp). The API key is read
           from HIERSLAM_LLM_API_KEY, else OPENAI_API_KEY (local servers may need none).
With --cache DIR (or --record), offline and openai answers are looked up in and recorded to the cache.

The tree goes to -o OUT (written atomically, only once it is complete and valid; an existing OUT only with
--overwrite) or to stdout;
progress and the summary go to stderr."""


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "build",
        help="build a tree from a class list",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--classes", required=True, type=Path, metavar="FILE", help="class list (id<TAB>name lines)"
    )
    parser.add_argument(
        "-o", "--output", type=Path, metavar="OUT", help="tree file to write (default: stdout)"
    )
    parser.add_argument(
        "--llm", choices=("replay", "offline", "openai"), default="replay", help="default: replay"
    )
    parser.add_argument(
        "--model",
        metavar="NAME",
        help=f"model name sent with every request (part of the cache key); default for replay/offline: "
        f"{DEFAULT_MODEL} (the shipped trees); required for openai",
    )
    parser.add_argument(
        "--base-url",
        metavar="URL",
        help="OpenAI-compatible endpoint, e.g. http://localhost:11434/v1 "
        "(default: $OPENAI_BASE_URL, else OpenAI)",
    )
    parser.add_argument(
        "--timeout", type=float, default=120.0, metavar="S", help="openai: seconds per request (default 120)"
    )
    parser.add_argument(
        "--max-retries", type=int, default=4, metavar="N", help="openai: retries per request (default 4)"
    )
    parser.add_argument(
        "--cache",
        type=Path,
        metavar="DIR",
        help="response cache folder (replay default: the shipped cache); offline/openai record into it",
    )
    parser.add_argument(
        "--record",
        action="store_true",
        help="offline/openai: record answers into the cache (--cache, default the shipped cache)",
    )
    parser.add_argument(
        "--seed", type=int, default=DEFAULT_SEED, help=f"K-means seed (default {DEFAULT_SEED})"
    )
    parser.add_argument(
        "--levels",
        default=",".join(DEFAULT_LEVELS),
        help=f"grouping levels above the classes: size first, then function levels, optionally geometry last "
        f"(default {','.join(DEFAULT_LEVELS)})",
    )
    parser.add_argument(
        "--meshes", type=Path, metavar="DIR", help="one mesh per class name for the shape level"
    )
    parser.add_argument("--name", help="tree name (default: the class list's file name without extension)")
    add_overwrite_option(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    levels = parse_levels(args.levels)
    if not 0 <= args.seed < 2**32:
        raise TreegenError(f"--seed {args.seed}: use an integer from 0 to 2**32 - 1")
    if not writes_stdout(args):
        check_output(args.output, args.overwrite)
    classes = load_class_list(args.classes)
    backend = make_backend(args)
    options = BuildOptions(
        levels=levels,
        model=args.model or DEFAULT_MODEL,
        seed=args.seed,
        name=args.name or args.classes.stem,
    )
    embedder = make_embedder(args.meshes) if "geometry" in levels else None
    stderr_progress(
        f"{len(classes)} classes from {args.classes}; levels {','.join(levels)}; backend {args.llm}"
    )
    tree, report = build_tree(classes, backend, embedder, options, progress_bars=True)
    text = tree.to_json()
    if writes_stdout(args):
        sys.stdout.write(text)
        sys.stdout.flush()
    else:
        check_output(args.output, args.overwrite)
        atomic_write_text(args.output, text)
    print(summary(tree, report, backend, args), file=sys.stderr)
    return 0


def writes_stdout(args: argparse.Namespace) -> bool:
    return args.output is None or str(args.output) == "-"


def make_backend(args: argparse.Namespace) -> LLMBackend:
    if args.llm != "openai" and args.base_url:
        raise TreegenError("--base-url only applies to --llm openai")
    if args.timeout <= 0 or args.max_retries < 0:
        raise TreegenError("--timeout must be > 0 and --max-retries >= 0")
    if args.llm == "replay":
        if args.record:
            raise TreegenError("--record needs a backend that answers: --llm offline or --llm openai")
        return ResponseCache(args.cache or default_cache_dir(), "replay")
    if args.llm == "offline":
        from treegen.llm.offline import OfflineBackend

        answering: LLMBackend = OfflineBackend()
    else:
        if not args.model:
            raise TreegenError(
                "--llm openai needs --model (e.g. gpt-4-turbo, or the model your server serves)"
            )
        from treegen.llm.openai_backend import OpenAIBackend

        answering = OpenAIBackend(
            args.model, base_url=args.base_url, timeout_s=args.timeout, max_retries=args.max_retries
        )
    if args.cache is None and not args.record:
        return answering
    return ResponseCache(args.cache or default_cache_dir(), "record", answering)


def make_embedder(meshes: Path | None) -> ShapeEmbedder:
    from treegen.shapes import MeshDirEmbedder, ProxyMeshEmbedder

    if meshes is None:
        return ProxyMeshEmbedder()
    if not meshes.is_dir():
        raise TreegenError(f"--meshes {meshes}: not a folder")
    return MeshDirEmbedder(meshes)


def summary(tree: Tree, report: BuildReport, backend: LLMBackend, args: argparse.Namespace) -> str:
    stats = tree_stats(tree)
    cache = ""
    if isinstance(backend, ResponseCache):
        cache = f"; cache {backend.directory}: {backend.hits} hits, {backend.misses} misses"
    fixes = (
        f"{report.format_retries} format retries, {report.reprompts} re-prompts for omitted items, "
        f"{report.extras_dropped} extra and {report.duplicates_dropped} duplicate items dropped, "
        f"{report.groups_merged} same-named groups merged, {report.count_warnings} group-count warnings"
    )
    return "\n".join(
        [
            f"treegen build: wrote {'stdout' if writes_stdout(args) else args.output}: tree {tree.name!r}, "
            f"{stats.flat_dims} classes",
            f"  levels:       {stats.num_levels} ({', '.join(tree.levels)})",
            f"  n_l:          {' + '.join(str(n) for n in stats.level_sizes)}",
            f"  one-hot dims: {stats.one_hot_dims} (flat: {stats.flat_dims})",
            f"  binary bits:  {stats.binary_bits}",
            f"  balance:      {stats.balance:.3f}; single-child groups: {stats.single_child_groups}",
            f"  backend:      {args.llm} (model {tree.provenance.llm_model}); answers originally from "
            f"{report.origin_counts()}",
            f"  requests:     {report.requests} ({report.cached} from cache){cache}",
            f"  validator:    {fixes}",
        ]
    )
