"""Every ``lidpm-data`` command in the docs (README.md, docs/*.md) against the real command line.

- Each documented command (the lines of fenced shell blocks, and inline spans such as `lidpm-data info STORE`)
  names a subcommand of :data:`pipelines.cli.app` whose options and arguments parse: click's ``make_context``,
  without running the command; a renamed or removed option fails here. ``AS_WRITTEN`` lists the few that
  cannot be parsed as written (a synopsis, a placeholder number) with the commands they stand for.
- Every option named alone in the prose (`--resample 32beam`) is an option of a command (or of the script
  that ``SCRIPT_OPTIONS`` names).
- Each documented command is run by a test: ``RUNS`` names it, and a new documented command without an entry
  fails; so does an entry whose test does not hold the command (this module) or its subcommand and options
  (another module). The runs are variants with tmp paths and small sizes. Which test runs which command:

  this module, on tiny synthetic worlds: sensors; synth (all seven, 2 scans of 128 columns); check; info
    (labelled, label-free); migrate (already version 2); build --config --force crop; model-summary (both
    presets); resample of a KITTI tree (kitti64-32), of a scan with a sensor file, of a store's gt into the
    store, of a run by raycasting; generate (all four, one 2-step scene); complete --refine none, of a file
    with --resample / --mount-offset. Slow: a store run again and with --force; complete of a folder with
    ddpm (the CPU for cuda); build with processes, on a tcp:// cluster with --rerun-every, with KISS-ICP and
    the comment's settings; evaluate of a store run (--out, --baseline scan); train (tiny --threads, paper for
    an epoch on the CPU, FT1 -> FT2, --task refine --checkpoint-every); import-checkpoint of the LiDPM
    fixture, complete with the import
  test_readme_tour.py: the README's tour (synth, build, info, resample --stage scene, complete --resample,
    evaluate)
  test_build.py: build DATASET STORE, build of the cached synthetic world
  test_drives.py: build of a folder of .pcd files with --poses kiss-icp
  test_kitti360.py, test_argoverse2.py: check and build of the real KITTI-360 and Argoverse 2 samples
  test_complete.py: complete of a store (--run, --scans)
  test_resample.py: resample of a file, of a store run's scene and completion (--stage run:NAME, --source)
  test_evaluate_cli.py: evaluate of two files (table, --json), of a store run (--baseline input)
  test_refine_complete.py: evaluate --stage refined|diffusion
  test_upstream.py: import-checkpoint of the LiDiff and refinement fixtures, complete with LiDiff's pipeline
  test_train_cli.py, test_refine_cli.py: train (tiny and --task refine, --max-steps, --resume; several stores
    with --scans per store and --keep-checkpoints)
  test_object_storage.py: build / complete on s3:// with a tcp:// cluster, info and train on s3://, torchrun
  not run: --install-completion (it edits the user's shell start-up file)
"""

from __future__ import annotations

import ast
import copy
import functools
import re
import shlex
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOC_FILES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]

# ----------------------------------------------------------------------------- extraction
SHELL_BLOCKS = {"", "bash", "sh", "shell", "console", "zsh"}  # fenced blocks whose lines are commands
SEPARATORS = {"&&", "||", ";", "|"}


@dataclass(frozen=True)
class DocCommand:
    where: str  # "docs/training.md:9"
    argv: tuple[str, ...]  # the words after ``lidpm-data`` (or ``python -m pipelines``)
    inline: bool  # a `...` span of the prose, not a line of a fenced block
    comment: str = ""  # what the line's comment says (and the comment lines right below it)

    @property
    def key(self) -> str:
        return " ".join(self.argv)


def _lidpm_argv(words: list[str]) -> list[str] | None:
    """The arguments of a ``lidpm-data`` (or ``-m pipelines``) command among one command's words (after
    environment assignments, ``nice -n 10``, ``torchrun ...``), None when it runs something else."""
    for i, w in enumerate(words):
        if w == "lidpm-data" or w.endswith("/lidpm-data"):
            return words[i + 1:]
        if w == "-m" and words[i + 1:i + 2] == ["pipelines"]:
            return words[i + 2:]
    return None


def _shell_commands(line: str) -> list[list[str]]:
    """The lidpm-data commands of one shell line: comments dropped, split at ``&&``, ``||``, ``;``, ``|``."""
    out, cur = [], []
    for w in [*shlex.split(line, comments=True), ";"]:
        if w not in SEPARATORS:
            cur.append(w)
            continue
        argv = _lidpm_argv(cur)
        if argv is not None:
            out.append(argv)
        cur = []
    return out


def extract(text: str, name: str) -> list[DocCommand]:
    """The lidpm-data commands of one markdown page: lines of fenced shell blocks (``\\`` continues a line;
    ``#`` starts a comment), then the inline code spans of the prose that start with ``lidpm-data``."""
    found: list[DocCommand] = []
    prose = []
    lines = text.splitlines()
    fence, lang, pending, start, last = None, "", "", 0, -1  # last: the line of the last command found
    for n, line in enumerate(lines, 1):
        stripped = line.strip()
        if fence is None and stripped[:3] in ("```", "~~~"):
            fence, lang = stripped[:3], stripped[3:].strip().lower()
            prose.append("")
            continue
        if fence is not None and stripped.startswith(fence):
            fence = None
            prose.append("")
            continue
        if fence is None:
            prose.append(line)
            continue
        prose.append("")
        if lang not in SHELL_BLOCKS:
            continue
        if stripped.startswith("#") and last == n - 1:  # the comment of the command above, continued
            c = found.pop()
            found.append(DocCommand(c.where, c.argv, False, f"{c.comment} {stripped[1:].strip()}"))
            last = n
            continue
        if not pending:
            start = n
        if stripped.endswith("\\"):
            pending += stripped[:-1] + " "
            continue
        if re.search(r"lidpm-data|-m pipelines", pending + line):  # (a block may be a tree, not commands)
            comment = re.search(r"(?:^|\s)#\s*(.*)$", line)
            for argv in _shell_commands(pending + line):
                found.append(DocCommand(f"{name}:{start}", tuple(argv), False, comment.group(1) if comment else ""))
                last = n
        pending = ""
    body = "\n".join(prose)
    for m in re.finditer(r"`([^`]+)`", body):
        span = m.group(1)
        if "\n\n" in span or not re.match(r"lidpm-data(\s|$)", span):
            continue
        line = body.count("\n", 0, m.start()) + 1
        found.append(DocCommand(f"{name}:{line}", tuple(shlex.split(span)[1:]), inline=True))
    return found


def doc_commands() -> list[DocCommand]:
    return [c for f in DOC_FILES for c in extract(f.read_text(), str(f.relative_to(ROOT)))]


#: Documented commands that cannot be parsed as written: why, and the commands they stand for (parsed instead).
AS_WRITTEN: dict[str, tuple[str, list[str]]] = {
    "build [DATASET] STORE": ("a synopsis: DATASET is optional", ["build DATASET STORE", "build STORE"]),
    "complete INPUT [--resample 32beam]": ("a synopsis: --resample is optional",
                                           ["complete INPUT", "complete INPUT --resample 32beam"]),
    "generate --layout turn --scenes N --out DIR": ("N stands for a number",
                                                    ["generate --layout turn --scenes 2 --out DIR"]),
    "evaluate STORE --run R --stage refined|diffusion --baseline input": (
        "one of two stages", ["evaluate STORE --run R --stage refined --baseline input",
                              "evaluate STORE --run R --stage diffusion --baseline input"]),
}

# ----------------------------------------------------------------------------- parsing
#: Placeholders of the docs that stand for paths, and what is created under tmp to stand for them where a
#: parameter must name an existing path (``click.Path(exists=True)``): every such word is replaced up front.
PLACEHOLDER_PATHS: list[tuple[str, str]] = [
    (r"\.(bin|ply|pcd|npy|ckpt|pt|yaml|json|txt)$", "file"),  # scan.bin, LIDPM.ckpt, build.yaml, road.txt
    (r"(\.zarr|/)$|^~/", "dir"),  # kitti.zarr, world/, ~/SemanticKITTI
    (r"^(STORE|DATASET|INPUT|OUT|RUN|DIR|W|R|FT\d)$", "dir"),  # the synopses' and recipes' folders
]


def stand_in(word: str, tmp: Path | None) -> str:
    """``word`` itself, or for a path placeholder (not a URL) a file or folder created under ``tmp`` (when
    given)."""
    if tmp is None or "://" in word or word.startswith("-"):
        return word
    for pattern, kind in PLACEHOLDER_PATHS:
        if re.search(pattern, word):
            path = tmp / "placeholders" / re.sub(r"[^A-Za-z0-9._-]+", "_", word.strip("~/"))
            if kind == "dir":
                path.mkdir(parents=True, exist_ok=True)
            else:
                path.parent.mkdir(parents=True, exist_ok=True)
                path.touch()
            return str(path)
    return word


class ParseProblem(Exception):
    pass


def cli_root():
    """The click group behind the Typer app (what ``lidpm-data`` runs)."""
    import typer

    from pipelines.cli import app

    return typer.main.get_command(app)


def parse(argv: list[str] | tuple[str, ...], tmp: Path | None, root=None) -> dict:
    """Parse a command's arguments as ``lidpm-data`` would, without running it (placeholders stand for paths
    under ``tmp``; ``None``: as they are); returns the parsed parameters. Raises :class:`ParseProblem` with
    click's message (no such command or option, a missing or extra argument, a value of the wrong type)."""
    root = root if root is not None else cli_root()
    if not argv:
        raise ParseProblem("no command")
    if argv[0].startswith("-"):  # the root's own options are eager callbacks (--version exits,
        names = {o for p in root.params for o in (*p.opts, *p.secondary_opts)}  # --install-completion edits
        unknown = [a for a in argv if a.startswith("-") and a.split("=")[0] not in names]  # a shell's rc file)
        if unknown:
            raise ParseProblem(f"No such option: {', '.join(unknown)}")
        return {}
    cmd = root.commands.get(argv[0])
    if cmd is None:
        raise ParseProblem(f"No such command {argv[0]!r} (commands: {', '.join(root.commands)})")
    parent = root.make_context("lidpm-data", [argv[0]])
    try:
        ctx = cmd.make_context(argv[0], [stand_in(a, tmp) for a in argv[1:]], parent=parent)
    except Exception as exc:
        if not hasattr(exc, "format_message"):  # click's UsageError / BadParameter, typer's own copy of click
            raise
        raise ParseProblem(exc.format_message()) from None
    params = dict(ctx.params)
    ctx.close()
    return params


def sensor_problems(params: dict) -> list[str]:
    """The values of --sensor / --resample that name no registered sensor (nor a .yaml/.json sensor file)."""
    from lidpm_data.sensors import ALIASES, SENSORS

    bad = []
    for name in ("sensor", "resample"):
        for value in str(params.get(name) or "").split(","):
            if value and value not in SENSORS and value not in ALIASES and not value.endswith((".yaml", ".json")):
                bad.append(f"--{name} {value}")
    return bad


def is_reference(cmd: DocCommand) -> bool:
    """An inline span that only names a command (`lidpm-data complete`): a reference, not an invocation."""
    return cmd.inline and len(cmd.argv) == 1 and not cmd.argv[0].startswith("-")


DOC_COMMANDS = doc_commands()


def test_the_docs_have_commands():
    keys = {c.key for c in DOC_COMMANDS}
    assert len(DOC_COMMANDS) > 60
    assert {"sensors", "info kitti.zarr", "model-summary --preset paper"} <= keys
    assert {c.argv[0] for c in DOC_COMMANDS if not c.argv[0].startswith("-")} == set(cli_root().commands)


@pytest.mark.parametrize("cmd", DOC_COMMANDS, ids=[f"{c.where} {c.key}" for c in DOC_COMMANDS])
def test_every_documented_command_parses(cmd, tmp_path):
    root = cli_root()
    if is_reference(cmd):
        assert cmd.argv[0] in root.commands, f"{cmd.where}: no command {cmd.argv[0]!r}"
        return
    stands_for = [cmd.key]
    if cmd.key in AS_WRITTEN:
        stands_for = AS_WRITTEN[cmd.key][1]
    for text in stands_for:
        try:
            params = parse(shlex.split(text), tmp_path, root)
        except ParseProblem as exc:
            pytest.fail(f"{cmd.where}: lidpm-data {text}: {exc}")
        assert not sensor_problems(params), f"{cmd.where}: lidpm-data {text}: {sensor_problems(params)}"


def test_as_written_entries_are_in_the_docs():
    keys = {c.key for c in DOC_COMMANDS}
    assert not [text for text in AS_WRITTEN if text not in keys], "AS_WRITTEN names commands no longer in the docs"


# ----------------------------------------------------------------------------- the extractor itself
SAMPLE = """# A page

Build it with `lidpm-data build DATASET STORE`, see `lidpm-data complete` and `make demo`.

```bash
lidpm-data synth out/ --scans 2 \\
    --azimuth 64        # a comment naming --bogus
                        # more
OMP_NUM_THREADS=1 nice -n 10 lidpm-data info "my store.zarr" && lidpm-data sensors | head
torchrun --nproc_per_node 2 -m pipelines train s.zarr -o r
python scripts/bundle_checkpoint.py a.pt b.pt --note "lidpm-data x"
```

```python
print("lidpm-data check x")
```

```
lidpm-data check tree/
```
"""


def test_extractor_finds_lines_continuations_wrappers_and_spans():
    got = [(c.where, c.argv, c.inline, c.comment) for c in extract(SAMPLE, "page.md")]
    assert got == [
        ("page.md:6", ("synth", "out/", "--scans", "2", "--azimuth", "64"), False, "a comment naming --bogus more"),
        ("page.md:9", ("info", "my store.zarr"), False, ""),
        ("page.md:9", ("sensors",), False, ""),
        ("page.md:10", ("train", "s.zarr", "-o", "r"), False, ""),
        ("page.md:19", ("check", "tree/"), False, ""),
        ("page.md:3", ("build", "DATASET", "STORE"), True, ""),
        ("page.md:3", ("complete",), True, ""),
    ]


@pytest.mark.parametrize(("argv", "problem"), [
    (["complete", "x.zarr", "--no-such-option"], "No such option: --no-such-option"),
    (["train", "s.zarr", "--out", "r", "--max-step", "1"], "No such option: --max-step"),  # a misspelling
    (["import-checkpoint", "--kind", "lidiff-refine", "a.ckpt"], "Missing argument 'out'"),  # a path too few
    (["info", "a.zarr", "b.zarr"], "unexpected extra argument"),
    (["synth", "--scans", "out", "2"], "Invalid value for '--scans'"),  # the folder and the count swapped
    (["resample", "STORE", "--stage", "run:NAME"], "Missing option '--sensor'"),
    (["completion", "x.zarr"], "No such command 'completion'"),
    (["--no-such-root-option"], "No such option: --no-such-root-option"),
])
def test_a_broken_command_is_reported(argv, problem, tmp_path):
    with pytest.raises(ParseProblem) as err:
        parse(argv, tmp_path)
    assert problem in str(err.value)


def test_a_renamed_option_in_the_code_fails_the_documented_commands(tmp_path):
    """Rename ``train --max-steps`` in a copy of the command line: the documented train commands that use it
    stop parsing, the others still parse."""
    root = copy.deepcopy(cli_root())
    opt = next(p for p in root.commands["train"].params if "--max-steps" in p.opts)
    opt.opts = ["--steps"]
    uses = [c for c in DOC_COMMANDS if c.argv[0] == "train" and "--max-steps" in c.argv]
    others = [c for c in DOC_COMMANDS if c.argv[0] == "train" and "--max-steps" not in c.argv and not is_reference(c)]
    assert uses and others
    for c in uses:
        with pytest.raises(ParseProblem, match="No such option: --max-steps"):
            parse(c.argv, tmp_path, root)
    for c in others:
        parse(c.argv, tmp_path, root)


def test_placeholders_stand_in_for_paths_that_must_exist(tmp_path):
    """A parameter declared ``exists=True`` gets a file or folder created under tmp for a placeholder word;
    a word that is no placeholder is refused as the command would refuse it."""
    import typer

    app = typer.Typer()

    @app.command("read")
    def read(src: Path = typer.Argument(..., exists=True, dir_okay=False),
             store: Path = typer.Option(None, "--store", exists=True, file_okay=False)) -> None:
        pass

    @app.command("other")  # (two commands: a group, as lidpm-data is)
    def other() -> None:
        pass

    root = typer.main.get_command(app)
    params = parse(["read", "scan.bin", "--store", "STORE"], tmp_path, root)
    assert params["src"].is_file() and params["store"].is_dir()
    assert params["src"].is_relative_to(tmp_path) and params["store"].name == "STORE"
    assert stand_in("s3://bucket/kitti.zarr", tmp_path) == "s3://bucket/kitti.zarr"
    with pytest.raises(ParseProblem, match="does not exist"):
        parse(["read", "notaplaceholder"], tmp_path, root)


def test_sensor_values_are_checked():
    assert sensor_problems({"sensor": "32beam", "resample": "hdl32e,vlp16"}) == []
    assert sensor_problems({"sensor": "my_lidar.yaml", "resample": None}) == []
    assert sensor_problems({"sensor": "hdl65", "resample": "vlp16,nope"}) == ["--sensor hdl65", "--resample nope"]


def test_every_option_named_in_the_prose_exists():
    """An inline `--option ...` span names an option of some command (or of the script SCRIPT_OPTIONS names)."""
    root = cli_root()
    names = {"--help"} | {o for c in [root, *root.commands.values()] for p in c.params
                          for o in (*p.opts, *p.secondary_opts)}
    unknown = []
    for f in DOC_FILES:
        text = f.read_text()
        for m in re.finditer(r"`(--[a-z][^`]*)`", text):
            opt = re.split(r"[\s=]", m.group(1))[0]
            if opt in names:
                continue
            script = SCRIPT_OPTIONS.get(opt)
            if script is None or f'"{opt}"' not in (ROOT / script).read_text():
                unknown.append(f"{f.relative_to(ROOT)}:{text.count(chr(10), 0, m.start()) + 1} {opt}")
    assert not unknown, f"options named in the docs that no command has: {unknown}"


#: Options the prose names that belong to a benchmark script, not to lidpm-data.
SCRIPT_OPTIONS = {"--quick": "benchmarks/bench_downstream.py", "--denoiser-check": "benchmarks/bench_generate.py",
                  "--direction": "benchmarks/bench_downstream.py", "--grid": "benchmarks/bench_labelfree_map.py",
                  "--onepass": "benchmarks/bench_complete.py", "--with-refine": "benchmarks/bench_complete.py",
                  "--sets": "benchmarks/bench_downstream.py", "--seeds": "benchmarks/bench_finetune.py",
                  "--baselines": "benchmarks/bench_finetune.py", "--world-seed": "benchmarks/bench_confidence.py",
                  "--diffusion-from": "benchmarks/bench_finetune.py", "--fused": "benchmarks/bench_finetune.py"}

# ----------------------------------------------------------------------------- which test runs each command
THIS = Path(__file__).name
#: Each documented command (its words after lidpm-data) and the test that runs it (a variant: tmp paths and
#: small sizes; ``A + B``: the two between them), or why none does. Commands that a parametrized test of this
#: module runs are added below.
RUNS: dict[str, str] = {
    # README.md
    "build world/ world.zarr": "test_readme_tour.py::test_the_readme_tour_runs",
    "info world.zarr": "test_readme_tour.py::test_the_readme_tour_runs",
    "resample world.zarr --stage scene --sensor 32beam --out w32": "test_readme_tour.py::test_the_readme_tour_runs",
    "complete world.zarr --scans 4,8 --run lidpm --resample 32beam": "test_readme_tour.py::test_the_readme_tour_runs",
    "evaluate world.zarr --run lidpm --out report/": "test_readme_tour.py::test_the_readme_tour_runs",
    "build drive/ drive.zarr --poses kiss-icp": "test_drives.py::test_build_a_folder_of_pcd_files",
    "check DATASET": f"{THIS}::test_check_info_migrate",
    "build [DATASET] STORE": "test_build.py::test_idempotent_and_force",
    "info STORE": f"{THIS}::test_check_info_migrate",
    "migrate STORE": f"{THIS}::test_check_info_migrate",
    "train STORE --out RUN": "test_train_cli.py::test_train_resume_rerun_and_bad_checkpoints",
    "model-summary --preset paper": f"{THIS}::test_model_summaries",
    "import-checkpoint SRC.ckpt OUT.pt": "test_upstream.py::test_diffusion_fixture_imports_and_reproduces_upstream",
    "complete INPUT [--resample 32beam]": "test_readme_tour.py::test_the_readme_tour_runs",
    "generate --layout turn --scenes N --out DIR": f"{THIS}::test_generate_commands",
    "resample INPUT --sensor 32beam --out OUT": "test_resample.py::test_cli_file_input",
    "evaluate PRED GT": "test_evaluate_cli.py::test_table_output",
    # docs/completion-and-resimulation.md
    "complete kitti.zarr --sequences 08 --scans 0-9 --run lidpm": f"{THIS}::test_a_store_run_resumes",
    "complete kitti.zarr --run unrefined --refine none": f"{THIS}::test_complete_commands",
    "complete kitti.zarr --run onepass --model onepass":
        "test_onepass.py::test_complete_model_onepass_on_a_store_and_a_file",
    "complete STORE --run R --model onepass|diffusion --scans 0,2,4,6,8,10 --keep all":
        "test_onepass.py::test_complete_model_onepass_on_a_store_and_a_file",
    "complete kitti.zarr --sequences 08 --scans 0-99 --run lidpm": f"{THIS}::test_a_store_run_resumes",
    "complete kitti.zarr --scans 0-9 --run lidpm --steps 50 --force": f"{THIS}::test_a_store_run_resumes",
    "complete scan.bin --out completed/ --resample 32beam": f"{THIS}::test_complete_commands",
    "complete scan.bin --out moved/ --resample 64beam --mount-offset 1.5,0,0": f"{THIS}::test_complete_commands",
    "complete scans/ --out out/ --checkpoint run/checkpoints/last.pt --sampler ddpm --device cuda":
        f"{THIS}::test_complete_a_folder_with_ddpm",
    "resample STORE --stage run:NAME --sensor 32beam": "test_resample.py::test_cli_store_stages",
    "sensors": f"{THIS}::test_sensors_lists_what_the_docs_name",
    "sensors --from OS-1-128.json -o os1_128.yaml": "test_sensors_measure.py::test_from_vendor_tables",
    "sensors --from drive/ --scans 10 -o my_lidar.yaml": "test_sensors_measure.py::test_measured_from_points_alone",
    "resample scan.ply --sensor 32beam --out out32": "test_resample.py::test_cli_file_input",
    "resample ~/SemanticKITTI -s 08 --sensor kitti64-32 --out kitti32": f"{THIS}::test_resample_commands",
    "resample store.zarr --stage run:NAME --sensor vlp16 --method raycast --out vlp16":
        f"{THIS}::test_resample_a_run_by_raycasting",
    "resample store.zarr --stage run:NAME --source completion --sensor 32beam --out c32":
        "test_resample.py::test_cli_store_stages",
    "resample store.zarr --stage gt --sensor 32beam": f"{THIS}::test_resample_commands",
    "resample scan.bin --sensor my_lidar.yaml --mount-offset 0,0,0.3 --ray-drop 0.1 --out o":
        f"{THIS}::test_resample_commands",
    # docs/data-and-store.md
    "build demo.zarr": "test_build.py::test_build_without_dataset_uses_the_cached_synthetic_world",
    "build ~/SemanticKITTI/dataset kitti.zarr --sequences 08 --scheduler processes --workers 8":
        f"{THIS}::test_build_commands",
    "build data kitti.zarr --scheduler tcp://HOST:8786 --rerun build.rrd --rerun-every 10":
        f"{THIS}::test_build_commands",
    "build data kitti.zarr --config build.yaml --force crop": f"{THIS}::test_check_info_migrate",
    "info kitti.zarr": f"{THIS}::test_check_info_migrate",
    "build drive_pcds/ drive.zarr --poses kiss-icp": "test_drives.py::test_build_a_folder_of_pcd_files",
    "build ~/kitti_raw_tree raw.zarr --poses kiss-icp --config build.yaml": f"{THIS}::test_build_commands",
    "info drive.zarr": f"{THIS}::test_info_of_a_label_free_store",
    # docs/data-and-store.md: nuScenes
    "check ~/nuscenes --scenes scene-0061,scene-0103": "test_reader_nuscenes.py::test_scenes_select_the_drives",
    "build ~/nuscenes nus.zarr --sequences 61": "test_reader_nuscenes.py::test_build_a_scene_by_its_number",
    "resample ~/nuscenes --sensor 64beam --out nus64":
        "test_reader_nuscenes.py::test_resample_a_nuscenes_root_to_64_beams",
    # docs/data-and-store.md: posed PCD folders
    "check ~/DynamicMap/00": "test_reader_posed_pcd.py::test_a_malformed_viewpoint_is_one_line_naming_the_file",
    "build ~/DynamicMap/00 dm00.zarr": "test_reader_posed_pcd.py::test_build_a_benchmark_folder",
    "resample ~/DynamicMap/00 --sensor 32beam --out dm32":
        "test_reader_posed_pcd.py::test_resample_a_benchmark_folder_from_its_sensor_poses",
    "check waymo_v2/ --scenes SEGMENT": "test_waymo.py::test_the_documented_commands_and_a_truncated_file",
    "build waymo_v2/ waymo.zarr": "test_waymo.py::test_the_documented_commands_and_a_truncated_file",
    "check drive.bag --topic /velodyne_points": "test_rosbag.py::test_a_bag_builds_with_kiss_icp_poses",
    "build drive.bag drive.zarr --poses kiss-icp": "test_rosbag.py::test_a_bag_builds_with_kiss_icp_poses",
    "check recording.pcap": "test_reader_ouster.py::test_check_command",
    # docs/data-and-store.md: the KITTI-360 and Argoverse 2 readers, on the real samples in ../shared/data
    "check ~/KITTI-360": "test_kitti360.py::test_check_reports_the_real_drive",
    "build ~/KITTI-360 k360.zarr --sequences 00 --config build.yaml": "test_kitti360.py::test_build_the_real_drive",
    "check ~/av2/sensor/val": "test_argoverse2.py::test_check_reports_the_real_log",
    "build ~/av2/sensor/val/LOG_ID av2.zarr": "test_argoverse2.py::test_build_the_real_log",
    # docs/evaluation.md
    "evaluate pred.ply gt.ply": "test_evaluate_cli.py::test_table_output",
    "evaluate pred.npy gt.npy --json": "test_evaluate_cli.py::test_json_keys_and_values",
    "evaluate kitti.zarr --run NAME --out reports/NAME": f"{THIS}::test_evaluate_a_store_run",
    "evaluate kitti.zarr --run NAME --baseline scan": f"{THIS}::test_evaluate_a_store_run",
    # docs/generation.md
    "generate --layout straight --scenes 4 --out gen/": f"{THIS}::test_generate_commands",
    "generate --layout turn --scenes 2 --out gen_turn --resample hdl64e --rerun gen_turn.rrd":
        f"{THIS}::test_generate_commands",
    "generate --layout road.txt --scenes 8 --first 8 --seed 3 --out gen_file": f"{THIS}::test_generate_commands",
    # docs/object-storage.md
    "build s3://bucket/SemanticKITTI s3://bucket/kitti.zarr --scheduler tcp://10.0.0.5:8786":
        "test_object_storage.py::test_cluster_without_shared_disk_builds_and_completes_on_s3",
    "complete s3://bucket/kitti.zarr --run lidpm --scans 0-99 --scheduler tcp://10.0.0.5:8786":
        "test_object_storage.py::test_cluster_without_shared_disk_builds_and_completes_on_s3",
    "info s3://bucket/kitti.zarr": "test_object_storage.py::test_build_info_resample_train_on_s3",
    "train s3://bucket/kitti.zarr --out runs/tiny": "test_object_storage.py::test_build_info_resample_train_on_s3",
    # docs/official-weights.md
    "import-checkpoint LIDPM.ckpt lidpm.pt": f"{THIS}::test_official_weights_commands",
    "import-checkpoint diff_net.ckpt lidiff.pt":
        "test_upstream.py::test_diffusion_fixture_imports_and_reproduces_upstream",
    "import-checkpoint refine_net.ckpt refine.pt --kind lidiff-refine":
        "test_upstream.py::test_refine_fixture_imports_and_reproduces_upstream",
    "complete scan.bin --out out/ --checkpoint lidpm.pt": f"{THIS}::test_official_weights_commands",
    "complete scan.bin --out out/ --checkpoint diff_net.ckpt --refine refine_net.ckpt":
        "test_upstream.py::test_complete_runs_on_upstream_checkpoints",
    # docs/training.md
    "train kitti.zarr --out runs/tiny --max-steps 2000 --threads 1": f"{THIS}::test_training_commands",
    "train kitti.zarr --out runs/tiny --max-steps 4000 --resume":
        "test_train_cli.py::test_train_resume_rerun_and_bad_checkpoints",
    "train kitti.zarr -o runs/paper --preset paper --device cuda --epochs 40 --rerun train.rrd":
        f"{THIS}::test_training_commands",
    "train kitti.zarr -o runs/paper --preset paper --device cuda":  # torchrun; the paper preset on the CPU
        f"test_object_storage.py::test_ddp_training_from_s3_under_torchrun + {THIS}::test_training_commands",
    "model-summary --preset refine-paper": f"{THIS}::test_model_summaries",
    "train kitti.zarr --out runs/refine --task refine --max-steps 2000 --threads 1":
        f"test_refine_cli.py::test_train_refine_resume_rerun_and_errors + {THIS}::test_training_commands",
    "train kitti.zarr --out runs/refine --task refine --max-steps 4000 --resume":
        "test_refine_cli.py::test_train_refine_resume_rerun_and_errors",
    "build W S.zarr": "test_build.py::test_idempotent_and_force",
    "train S.zarr --out FT1 --init bundled --t-max 300 --lr 1e-3 --threads 1": f"{THIS}::test_training_commands",
    "train S.zarr --out FT2 --init FT1/checkpoints/last.pt --t-max 300 --lr 2.5e-4 --threads 1":
        f"{THIS}::test_training_commands",
    "train S.zarr --out R --task refine --lr 1e-3 --threads 1 --checkpoint-every 50":
        f"{THIS}::test_training_commands",
    "train kitti.zarr --out runs/onepass --task onepass --init bundled --max-steps 2000 --threads 1":
        "test_onepass.py::test_train_task_onepass_on_the_cli",
    "train S.zarr --out R1 --task onepass --init bundled --lr 5e-4 --threads 1 --checkpoint-every 100":
        "test_onepass.py::test_train_task_onepass_on_the_cli",
    "build drive015/ drive015.zarr --poses kiss-icp": "test_drives.py::test_build_a_folder_of_pcd_files",
    "train S.zarr drive015.zarr drive015.zarr drive015.zarr --scans all --scans 0-15 --scans 0-15 --scans 0-15 "
    "--out FT3 --init bundled --t-max 300 --lr 3e-4 --threads 1 --checkpoint-every 100 --keep-checkpoints":
        "test_train_cli.py::test_train_on_several_stores_with_a_scan_selection",
    "train S.zarr drive015.zarr drive015.zarr drive015.zarr --scans all --scans 0-15 --scans 0-15 --scans 0-15 "
    "--out RT1 --task refine --init bundled --lr 1e-4 --threads 1 --checkpoint-every 250 --keep-checkpoints":
        "test_refine_cli.py::test_train_refine_fine_tunes_the_bundled_refinement_model + "
        "test_train_cli.py::test_train_on_several_stores_with_a_scan_selection",
    "complete S.zarr --run diff --refine none --keep all --scans 0,4,8,12,16,20,24,28,32,36,40,44,48":
        "test_onepass.py::test_complete_model_onepass_on_a_store_and_a_file",
    "complete drive015.zarr --run diff --refine none --keep all":
        "test_onepass.py::test_complete_model_onepass_on_a_store_and_a_file",
    "train S.zarr drive015.zarr --scans 0,4,8,12,16,20,24,28,32,36,40,44,48 --scans all --out RD1 --task refine "
    "--init bundled --lr 1e-4 --threads 1 --checkpoint-every 200 --keep-checkpoints --input-run diff --max-steps 800":
        "test_refine_cli.py::test_train_refine_on_a_runs_stored_completions + "
        "test_train_cli.py::test_train_on_several_stores_with_a_scan_selection",
    "build W17 S17.zarr": "test_build.py::test_idempotent_and_force",
    "train S17.zarr S.zarr drive015.zarr drive015.zarr drive015.zarr drive015.zarr drive015.zarr --scans all "
    "--scans all --scans 0-15 --scans 0-15 --scans 0-15 --scans 0-15 --scans 0-15 --out FT4 --init bundled "
    "--t-max 300 --lr 1e-4 --threads 1 --checkpoint-every 200 --keep-checkpoints":
        "test_train_cli.py::test_train_on_several_stores_with_a_scan_selection",
    "train S.zarr --out FT6 --init bundled --t-max 300 --lr 1e-4 --threads 1 --checkpoint-every 100 --keep-checkpoints "
    "--max-steps 1200": f"{THIS}::test_training_commands",
    "complete STORE --run R --scans 0,2,4,6,8,10": "test_complete.py::test_cli_store_run",
    "evaluate STORE --run R --stage refined|diffusion --baseline input":
        "test_refine_complete.py::test_cli_refine_options_evaluate_stages_and_files"
        " + test_evaluate_cli.py::test_store_mode_on_a_built_store",
    # docs/reliability.md
    "--install-completion": "not run: it writes completion into the user's shell start-up file (typer's own)",
}
SYNTH_KEYS = sorted({c.key for c in DOC_COMMANDS if c.argv[0] == "synth" and not is_reference(c)})
RUNS.update({k: f"{THIS}::test_synth_commands" for k in SYNTH_KEYS})


@functools.cache
def _functions(file: str) -> dict[str, tuple[ast.FunctionDef, str]]:
    """The module-level functions of ``tests/FILE`` and their sources."""
    text = (ROOT / "tests" / file).read_text()
    lines = text.splitlines()
    return {n.name: (n, "\n".join(lines[n.lineno - 1:n.end_lineno])) for n in ast.parse(text).body
            if isinstance(n, ast.FunctionDef)}


def _function(file: str, name: str) -> str | None:
    """The source of test ``name`` of ``tests/FILE`` and of the file's helpers it calls (``_cli``...)."""
    defs = _functions(file)
    if name not in defs:
        return None
    called = {c.func.id for c in ast.walk(defs[name][0]) if isinstance(c, ast.Call) and isinstance(c.func, ast.Name)}
    return "\n".join(defs[n][1] for n in [name, *sorted(called & defs.keys())])


def _options(key: str) -> set[str]:
    return {w.split("=")[0] for w in shlex.split(key) if w.startswith("--")}


def test_every_documented_command_is_run_by_a_test():
    """RUNS names a test for each documented command (references to a command by name aside) and nothing
    else, and the test runs it: a test of this module holds the command (or has it as a parameter), the
    README tour's test runs the tour; otherwise the tests named name the subcommand and every option of the
    command between them."""
    from test_readme_tour import tour_commands

    keys = {c.key for c in DOC_COMMANDS if not is_reference(c)}
    assert not sorted(keys - RUNS.keys()), "documented commands no test runs: add them to RUNS"
    assert not sorted(RUNS.keys() - keys), "RUNS names commands that are no longer in the docs"
    tour = {" ".join(argv) for argv in tour_commands()}
    wrong = []
    for key, where in RUNS.items():
        if where.startswith("not run: "):
            continue
        subs, opts, held = set(), set(), False
        for test in where.split(" + "):
            file, name = test.split("::")
            src = _function(file, name)
            if src is None:
                wrong.append(f"{key!r}: no test {test}")
                continue
            if file == THIS:
                params = [v for m in getattr(globals()[name], "pytestmark", []) if m.name == "parametrize"
                          for v in m.args[1]]
                runs = {k for k in DOC_KEYS if k in src} | set(params)
            else:
                runs = tour if "tour_commands()" in src else set()
            held |= key in runs
            subs |= {k.split()[0] for k in runs} | set(re.findall(r'"([a-z][a-z-]+)"', src))
            opts |= {o for k in runs for o in _options(k)} | set(re.findall(r'"(--[a-z][a-z0-9-]*)"', src))
        if not held and (shlex.split(key)[0] not in subs or not _options(key) <= opts):
            wrong.append(f"{where} does not run {key!r} (missing: {sorted(_options(key) - opts)})")
    assert not wrong, "\n".join(wrong)


# ----------------------------------------------------------------------------- running them
DOC_KEYS = {c.key for c in DOC_COMMANDS}


def documented(key: str, sizes: dict[str, str] | None = None) -> list[str]:
    """The documented command ``key`` as arguments, to run from the test's folder (``~/`` is that folder),
    with the options of ``sizes`` set or added (small sizes; the CPU for a GPU)."""
    assert key in DOC_KEYS, f"{key!r} is not (or no longer) a documented command"
    argv = [w[2:] if w.startswith("~/") else w for w in shlex.split(key)]
    for opt, value in (sizes or {}).items():
        if opt in argv:
            argv[argv.index(opt) + 1] = value
        else:
            argv += [opt, value]
    return argv


def doc_command(key: str) -> DocCommand:
    """The documented command ``key`` (where it appears more than once, one with a comment)."""
    found = sorted((c for c in DOC_COMMANDS if c.key == key), key=lambda c: not c.comment)
    assert found, f"{key!r} is not (or no longer) a documented command"
    return found[0]


def lidpm(argv: list[str]):
    """Run ``lidpm-data ARGV`` in this process, 250 columns wide; it must succeed."""
    from unittest import mock

    from typer.testing import CliRunner

    from pipelines.cli import app
    from pipelines.commands._common import console

    # rich fixes a console's width when it is made if COLUMNS is set then (pytest-xdist's workers set 80)
    with mock.patch.object(console, "_width", None):
        res = CliRunner().invoke(app, argv, env={"COLUMNS": "250"})
    assert res.exit_code == 0, f"lidpm-data {shlex.join(argv)}\n{res.output}"
    return res


@pytest.fixture
def here(tmp_path, monkeypatch):
    """Run the documented commands from a fresh folder, as a user would (their relative paths land in it)."""
    monkeypatch.chdir(tmp_path)
    return tmp_path


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    """A folder holding a tiny labelled KITTI tree ``data`` (sequence 08, 4 scans, as most of the docs'
    examples), its build settings ``build.yaml`` (small samples) and its store ``kitti.zarr``; tests copy what
    they change."""
    import yaml
    from _buildtools import SMALL, tiny_world

    from lidpm_data.store.build_config import BuildConfig
    from pipelines.build import build

    base = tmp_path_factory.mktemp("docs_world")
    tiny_world(base / "data", n_scans=4, seq="08")
    (base / "build.yaml").write_text(yaml.safe_dump(SMALL))
    build(base / "data", base / "kitti.zarr", config=BuildConfig(**SMALL), scheduler="synchronous")
    return base


def copy_in(src: Path, dst: Path) -> Path:
    import shutil

    (shutil.copytree if src.is_dir() else shutil.copy)(src, dst)
    return dst


def with_toy_run(store: Path, name: str = "NAME") -> Path:
    """Give ``store`` a completion run ``name``: each scan's ground truth, slightly moved."""
    import numpy as np

    from lidpm_data.store import open_store

    st = open_store(store, "a")
    st.create_run(name, {"what": "a stand-in completion"})
    rng = np.random.default_rng(0)
    for seq, i in st.scan_keys("sample"):
        gt = st.read_gt(seq, i)
        st.write_run(name, seq, i, (gt + rng.normal(0, 0.05, gt.shape)).astype(np.float32))
    return store


def on_beams(points, sensor) -> bool:
    """Every point lies on one of the sensor's beams (elevation within 0.05 degrees)."""
    import numpy as np

    el = np.degrees(np.arctan2(points[:, 2], np.linalg.norm(points[:, :2], axis=1)))
    return bool(len(points)) and float(np.abs(el[:, None] - np.asarray(sensor.elevation_deg)[None]).min(1).max()) < 0.05


def test_sensors_lists_what_the_docs_name(here):
    """The docs' comment names every registered sensor and its aliases; the command lists them all."""
    from lidpm_data.sensors import ALIASES, SENSORS

    cmd = doc_command("sensors")
    named = re.findall(r"([\w-]+)(?: \(([^)]*)\))?", cmd.comment)
    assert {n for n, _ in named} == set(SENSORS), cmd.comment
    for name, aliases in named:
        assert {a for a, t in ALIASES.items() if t == name} >= {a.strip() for a in aliases.split(",") if a}, name
    out = lidpm(documented("sensors")).output
    assert not [name for name in [*SENSORS, *ALIASES] if name not in out], out


@pytest.mark.parametrize("key", SYNTH_KEYS)
def test_synth_commands(key, here):
    """Two scans of 128 columns each: the sequences, sensor and sweep the command names."""
    import json

    from lidpm_data.formats import kitti
    from lidpm_data.sensors import get_sensor

    argv = documented(key, {"--scans": "2", "--azimuth": "128"})
    lidpm(argv)
    opts = parse(argv, None)  # what the command was given
    seqs = opts["sequences"].split(",")
    assert sorted(p.name for p in (opts["out"] / "sequences").iterdir()) == seqs
    for seq in seqs:
        s = kitti.open_sequence(opts["out"], seq)
        assert len(s) == 2 and s.has_labels and len(s.poses) == 2
        meta = json.loads((opts["out"] / "sequences" / seq / "synth" / "config.json").read_text())
        assert meta["config"]["sweep"] == opts["sweep"] and meta["config"]["seed"] == opts["seed"]
        sensor = get_sensor(opts["sensor"])
        assert meta["sensor"]["name"] == sensor.name
        if not opts["sweep"]:  # a swept scan is measured from a moving origin
            assert on_beams(s.read_scan(0), sensor) and not on_beams(s.read_scan(0), get_sensor("vlp16"))


def test_check_info_migrate(here, world):
    """check of a tree, build --force crop (the same crops again), info of the store, migrate of a store
    that is already version 2."""
    from _buildtools import store_arrays

    copy_in(world / "data", here / "DATASET")
    assert "ok: 1 sequence(s) read without error" in lidpm(documented("check DATASET")).output
    copy_in(world / "data", here / "data")
    copy_in(world / "build.yaml", here / "build.yaml")
    copy_in(world / "kitti.zarr", here / "kitti.zarr")
    res = lidpm(documented("build data kitti.zarr --config build.yaml --force crop"))
    lines = {line.split()[1]: line for line in res.output.splitlines() if line.startswith("│ ")}
    assert "4 scans │           0 │        4" in lines["crop"] and "0 │        4" in lines["sample"], res.output
    before, after = store_arrays(world / "kitti.zarr"), store_arrays(here / "kitti.zarr")
    assert before.keys() == after.keys()
    assert all((before[k] == after[k]).all() for k in before)
    out = lidpm(documented("info kitti.zarr")).output
    assert "lidpm-store v2" in out and "how each map was made" in out and "│ 08  │     4 │ 4/4 │ done │  4/4 │" in out
    copy_in(world / "kitti.zarr", here / "STORE")
    assert "lidpm-store v2" in lidpm(documented("info STORE")).output
    out = " ".join(lidpm(documented("migrate STORE")).output.split())
    assert "already format version 2 (nothing to migrate)" in out


def test_model_summaries(here):
    """The parameter counts the docs' comments give."""
    for key in ("model-summary --preset paper", "model-summary --preset refine-paper"):
        claim = re.search(r"parameters: (\d+)", doc_command(key).comment)
        assert lidpm(documented(key)).output.strip().splitlines()[-1] == f"parameters: {claim.group(1)}"


def test_resample_commands(here, world):
    """A KITTI tree's sequence 08 to kitti64-32; a scan with a sensor file, moved 0.3 m up, 10 % of the rays
    dropped; a store's ground-truth crops into the store, where the comment says."""
    import json

    import numpy as np
    from _buildtools import tiny_world

    from lidpm_data.formats import kitti
    from lidpm_data.sensors import get_sensor, load_sensor_file
    from lidpm_data.store import open_store

    tiny_world(here / "SemanticKITTI", n_scans=2, seq="08")
    tiny_world(here / "SemanticKITTI", n_scans=1, seq="00")  # left out by -s 08
    lidpm(documented("resample ~/SemanticKITTI -s 08 --sensor kitti64-32 --out kitti32"))
    assert [p.name for p in (here / "kitti32" / "sequences").iterdir()] == ["08"]
    seq = kitti.open_sequence(here / "kitti32", "08")
    assert len(seq) == 2 and seq.has_labels and on_beams(seq.read_scan(1), get_sensor("kitti64-32"))

    scan = kitti.open_sequence(world / "data", "08").read_scan(0)
    kitti.write_bin(here / "scan.bin", scan)
    (here / "my_lidar.yaml").write_text("fov_up: 5\nfov_down: -25\nn_beams: 8\nn_azimuth: 600\n")
    lidpm(documented("resample scan.bin --sensor my_lidar.yaml --mount-offset 0,0,0.3 --ray-drop 0.1 --out o"))
    meta = json.loads((here / "o/sequences/00/resample.json").read_text())
    assert meta["new_sensor_origin_in_source_frame"] == [0.0, 0.0, 0.3] and meta["config"]["ray_drop"] == 0.1
    out = kitti.open_sequence(here / "o", "00").read_scan(0)
    assert on_beams(out, load_sensor_file(here / "my_lidar.yaml"))
    assert not on_beams(out + np.array([0, 0, 0.3, 0], np.float32), load_sensor_file(here / "my_lidar.yaml"))

    copy_in(world / "kitti.zarr", here / "store.zarr")
    cmd = doc_command("resample store.zarr --stage gt --sensor 32beam")
    lidpm(documented(cmd.key))
    assert cmd.comment == "into store.zarr/resampled/hdl32e_gt" and (here / cmd.comment[5:]).is_dir()
    assert open_store(here / "store.zarr").resampled_keys("hdl32e_gt") == [("08", i) for i in range(4)]


def test_generate_commands(here):
    """One scene of 2,000 start points in 2 steps for each documented generate command: the folders the
    comment lists, the resampled tree, the recording, the first scene's number."""
    from lidpm_data.formats import kitti

    sizes = {"--scenes": "1", "--points": "2000", "--steps": "2"}
    cmd = doc_command("generate --layout straight --scenes 4 --out gen/")
    lidpm(documented(cmd.key, sizes))
    assert cmd.comment.split(", ") == ["gen/ply", "gen/sequences/00", "gen/start", "gen/diffusion"]
    assert all((here / p).is_dir() for p in cmd.comment.split(", "))
    assert (here / "gen/ply/000000.ply").is_file()
    lidpm(documented("generate --layout turn --scenes 2 --out gen_turn --resample hdl64e --rerun gen_turn.rrd",
                     sizes))
    assert len(kitti.open_sequence(here / "gen_turn/resampled_hdl64e", "00")) == 1
    assert (here / "gen_turn.rrd").stat().st_size > 0
    (here / "road.txt").write_text("# a bend\n0 0\n40 0\n60 20\n")
    lidpm(documented("generate --layout road.txt --scenes 8 --first 8 --seed 3 --out gen_file", sizes))
    assert sorted(p.name for p in (here / "gen_file/ply").iterdir()) == ["000008.ply"]
    lidpm(documented("generate --layout turn --scenes N --out DIR", sizes))  # the README's synopsis
    assert sorted(p.name for p in (here / "DIR/ply").iterdir()) == ["000000.ply"]


#: Small completions: 150 condition points, 2 solver steps, the first scan of a store.
COMPLETE_SIZES = {"--steps": "2", "--cond-points": "150"}


def test_complete_commands(here, world):
    """A store run without refinement (the diffusion output only); a scan file into the folders the comment
    lists, resimulated as an HDL-32E; the same seen from a sensor 1.5 m forward."""
    import json

    from lidpm_data.errors import DataError
    from lidpm_data.formats import kitti
    from lidpm_data.store import open_store

    copy_in(world / "kitti.zarr", here / "kitti.zarr")
    lidpm(documented("complete kitti.zarr --run unrefined --refine none", {**COMPLETE_SIZES, "--scans": "0"}))
    st = open_store(here / "kitti.zarr")
    assert st.run_keys("unrefined") == [("08", 0)]
    assert len(st.read_run("unrefined", "08", 0, stage="diffusion")) > 0
    with pytest.raises(DataError, match="without refinement"):
        st.read_run("unrefined", "08", 0, stage="refined")

    kitti.write_bin(here / "scan.bin", kitti.open_sequence(world / "data", "08").read_scan(0))
    cmd = doc_command("complete scan.bin --out completed/ --resample 32beam")
    lidpm(documented(cmd.key, COMPLETE_SIZES))
    folders = [f.strip().rstrip("/") for f in cmd.comment.split(",")]
    assert folders == ["ply", "diffusion", "velodyne", "fused", "resampled_hdl32e"]
    made = [p.name for p in (here / "completed").iterdir() if p.is_dir() and not p.name.startswith(".")]
    assert sorted(made) == sorted(folders)
    assert len(kitti.open_sequence(here / "completed/resampled_hdl32e", "00")) == 1
    lidpm(documented("complete scan.bin --out moved/ --resample 64beam --mount-offset 1.5,0,0", COMPLETE_SIZES))
    meta = json.loads((here / "moved/resampled_hdl64e/sequences/00/resample.json").read_text())
    assert meta["new_sensor_origin_in_source_frame"] == [1.5, 0.0, 0.0]


@pytest.mark.slow
def test_evaluate_a_store_run(here, world):
    """A run scored beside the raw scan, the fused scene and the model's input into reports/NAME (one BEV
    picture), and beside the raw scan only (none)."""
    import json

    copy_in(world / "kitti.zarr", here / "kitti.zarr")
    with_toy_run(here / "kitti.zarr")
    lidpm(documented("evaluate kitti.zarr --run NAME --out reports/NAME", {"--images": "1"}))
    doc = json.loads((here / "reports/NAME/metrics.json").read_text())
    assert list(doc["dataset"]) == ["model", "scan", "fused", "input"] and len(doc["scans"]) == 4
    assert (here / "reports/NAME/summary.png").is_file()
    out = lidpm(documented("evaluate kitti.zarr --run NAME --baseline scan", {"--images": "0"})).output
    reports = [p for p in here.iterdir() if p.is_dir() and p.name != "reports" and (p / "metrics.json").is_file()]
    assert len(reports) == 1 and list(json.loads((reports[0] / "metrics.json").read_text())["dataset"]) == [
        "model", "scan"]
    assert "CD" in out


def test_info_of_a_label_free_store(here):
    """A drive without labels: info says its moving things were removed by visibility."""
    import shutil

    from _buildtools import SMALL

    from lidpm_data.store.build_config import BuildConfig
    from lidpm_data.synth import SynthConfig, generate_world
    from pipelines.build import build

    generate_world(here / "drive", SynthConfig(sequences=["00"], n_scans=4, n_azimuth=256, seed=0))
    shutil.rmtree(here / "drive/sequences/00/labels")
    build(here / "drive", here / "drive.zarr", config=BuildConfig(**SMALL), scheduler="synchronous")
    cmd = doc_command("info drive.zarr")
    out = lidpm(documented(cmd.key)).output
    table = out[out.index(cmd.comment.strip('"')):]
    row = next(line for line in table.splitlines() if line.startswith("│ 00 "))
    cells = [c.strip() for c in row.strip("│").split("│")]
    assert cells[0] == "00" and cells[1].startswith("semantickitti") and cells[2] == "poses.txt", cells
    assert cells[5] == "none" and "visibility".startswith(cells[6].rstrip("…")), cells  # no labels: by visibility


def test_resample_a_run_by_raycasting(here, world):
    """A run's sequence scenes (the scan, the drive's map, the completion) ray cast as a VLP-16."""
    import numpy as np

    from lidpm_data.formats import kitti
    from lidpm_data.sensors import get_sensor

    with_toy_run(copy_in(world / "kitti.zarr", here / "store.zarr"))
    cmd = doc_command("resample store.zarr --stage run:NAME --sensor vlp16 --method raycast --out vlp16")
    lidpm(documented(cmd.key))
    assert cmd.comment.startswith("the sequence scenes")
    seq = kitti.open_sequence(here / "vlp16", "08")
    assert len(seq) == 4 and on_beams(seq.read_scan(0), get_sensor("vlp16"))
    source = np.fromfile(here / "vlp16/sequences/08/source/000000.bin", np.uint8)
    assert set(np.unique(source)) == {0, 1, 2}  # scan, map, completed: the scene, not the fused scan


@pytest.mark.slow
def test_complete_a_folder_with_ddpm(here):
    """DDPM from t0 = 5 on the CPU (the docs' GPU), with a checkpoint given by its path."""
    from _buildtools import tiny_world

    from lidpm_data.formats import kitti
    from pipelines.complete import default_checkpoint

    (here / "run/checkpoints").mkdir(parents=True)
    copy_in(Path(default_checkpoint()), here / "run/checkpoints/last.pt")

    tiny_world(here / "w", n_scans=2)
    (here / "scans").mkdir()
    for i in range(2):
        kitti.write_bin(here / f"scans/{i:06d}.bin", kitti.open_sequence(here / "w", "00").read_scan(i))
    key = "complete scans/ --out out/ --checkpoint run/checkpoints/last.pt --sampler ddpm --device cuda"
    res = lidpm(documented(key, {"--device": "cpu", "--t0": "5", "--cond-points": "150", "--refine": "none"}))
    assert sorted(p.name for p in (here / "out/ply").iterdir()) == ["000000.ply", "000001.ply"], res.output
    assert "ddpm" in res.output


@pytest.mark.slow
def test_training_commands(here, world):
    """One step of each documented training command (the paper preset for one epoch on the CPU): a
    fine-tuning chain bundled → FT1 → FT2, the refinement network with --checkpoint-every."""
    import shutil

    import torch
    import yaml

    for name in ("kitti.zarr", "S.zarr"):
        copy_in(world / "kitti.zarr", here / name)
    small = {"--n-points": "1000", "--n-cond": "150"}
    lidpm(documented("train kitti.zarr --out runs/tiny --max-steps 2000 --threads 1", {**small, "--max-steps": "1"}))
    assert torch.load(here / "runs/tiny/checkpoints/last.pt", weights_only=True)["step"] == 1
    out = lidpm(documented("train kitti.zarr -o runs/paper --preset paper --device cuda --epochs 40 --rerun train.rrd",
                           {**small, "--device": "cpu", "--epochs": "1"})).output
    assert "preset paper" in out and (here / "train.rrd").stat().st_size > 0
    shutil.rmtree(here / "runs/paper")  # 375 MB
    one = {**small, "--max-steps": "1"}
    lidpm(documented("train S.zarr --out FT1 --init bundled --t-max 300 --lr 1e-3 --threads 1", one))
    lidpm(documented("train S.zarr --out FT2 --init FT1/checkpoints/last.pt --t-max 300 --lr 2.5e-4 --threads 1",
                     one))
    cfg = yaml.safe_load((here / "FT2/config.yaml").read_text())
    assert cfg["init_from"].endswith("FT1/checkpoints/last.pt") and cfg["t_max"] == 300 and cfg["lr"] == 2.5e-4
    lidpm(documented("train S.zarr --out FT6 --init bundled --t-max 300 --lr 1e-4 --threads 1 --checkpoint-every 100 --keep-checkpoints --max-steps 1200",  # noqa: E501
                     {**one, "--checkpoint-every": "1"}))
    assert (here / "FT6/checkpoints/step_0000001.pt").is_file()
    lidpm(documented("train S.zarr --out R --task refine --lr 1e-3 --threads 1 --checkpoint-every 50",
                     {"--n-points": "500", "--max-steps": "1"}))
    raw = torch.load(here / "R/checkpoints/last.pt", weights_only=True)
    assert raw["task"] == "refine" and raw["step"] == 1


@pytest.mark.slow
def test_a_store_run_resumes(here, world):
    """A run of sequence 08; the same command over more scans completes only the new one; other settings
    with --force recompute (scan 0, then 0-1; 2 steps, then 3)."""
    from lidpm_data.store import open_store

    copy_in(world / "kitti.zarr", here / "kitti.zarr")
    first = lidpm(documented("complete kitti.zarr --sequences 08 --scans 0-9 --run lidpm",
                             {**COMPLETE_SIZES, "--scans": "0"})).output
    assert "completed 1 scan(s)" in first
    cmd = doc_command("complete kitti.zarr --sequences 08 --scans 0-99 --run lidpm")
    again = lidpm(documented(cmd.key, {**COMPLETE_SIZES, "--scans": "0-1"})).output
    assert cmd.comment.startswith("again: skips the") and "completed 1 scan(s), skipped 1" in " ".join(again.split())
    before = open_store(here / "kitti.zarr").read_run("lidpm", "08", 0)
    forced = lidpm(documented("complete kitti.zarr --scans 0-9 --run lidpm --steps 50 --force",
                              {**COMPLETE_SIZES, "--scans": "0", "--steps": "3"})).output
    assert "completed 1 scan(s)" in forced
    st = open_store(here / "kitti.zarr")
    assert st.run_config("lidpm")["steps"] == 3 and st.run_keys("lidpm") == [("08", 0), ("08", 1)]
    assert st.read_run("lidpm", "08", 0).tobytes() != before.tobytes()


@pytest.mark.slow
def test_build_commands(here, world):
    """build in worker processes (2, not 8); on a dask cluster's tcp:// scheduler with a recording of every
    10th scan; a swept drive without labels or poses: KISS-ICP poses, the build settings the comment gives."""
    import shutil

    import yaml
    from distributed import LocalCluster

    from lidpm_data.store import open_store
    from lidpm_data.synth import SynthConfig, generate_world

    copy_in(world / "data", here / "SemanticKITTI" / "dataset")
    copy_in(world / "build.yaml", here / "small.yaml")
    small = {"--config": "small.yaml"}
    lidpm(documented("build ~/SemanticKITTI/dataset kitti.zarr --sequences 08 --scheduler processes --workers 8",
                     {**small, "--workers": "2"}))
    assert open_store(here / "kitti.zarr").scan_keys() == [("08", i) for i in range(4)]

    copy_in(world / "data", here / "data")
    key = "build data kitti.zarr --scheduler tcp://HOST:8786 --rerun build.rrd --rerun-every 10"
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, protocol="tcp",
                      dashboard_address=None) as cluster:
        argv = [cluster.scheduler_address if w == "tcp://HOST:8786" else w for w in documented(key, small)]
        shutil.rmtree(here / "kitti.zarr")
        lidpm(argv)
    assert open_store(here / "kitti.zarr").scan_keys() == [("08", i) for i in range(4)]
    assert (here / "build.rrd").stat().st_size > 0

    generate_world(here / "kitti_raw_tree", SynthConfig(sequences=["00"], n_scans=4, n_azimuth=256, sweep=True))
    shutil.rmtree(here / "kitti_raw_tree/sequences/00/labels")
    (here / "kitti_raw_tree/sequences/00/poses.txt").unlink()
    cmd = doc_command("build ~/kitti_raw_tree raw.zarr --poses kiss-icp --config build.yaml")
    settings = dict(part.split(": ") for part in cmd.comment.split(", "))
    small_settings = yaml.safe_load((world / "build.yaml").read_text())
    (here / "build.yaml").write_text(yaml.safe_dump({**small_settings, **settings}))
    lidpm(documented(cmd.key))
    out = lidpm(["info", "raw.zarr"]).output
    table = out[out.index("how each map was made"):]
    row = next(line for line in table.splitlines() if line.startswith("│ 00 "))
    cells = [c.strip() for c in row.strip("│").split("│")]
    shown = cells[6].rstrip("…")  # a narrow console cuts the cell
    assert cells[2].startswith("kiss-icp") and len(shown) >= 4 and settings["map_dynamic"].startswith(shown), cells
    assert cells[7] == "yes", cells


@pytest.mark.slow
def test_official_weights_commands(here, shared_data):
    """The LiDPM fixture (random weights, channel ratio 0.25) imported, saying what the comment lists, then a
    scan completed with the import (300 condition points, 1 step: the output is noise)."""
    import json

    from lidpm_data.formats import kitti
    from lidpm_model.toy import toy_scene

    copy_in(shared_data / "upstream_checkpoints" / "lidpm_cr025.ckpt", here / "LIDPM.ckpt")
    cmd = doc_command("import-checkpoint LIDPM.ckpt lidpm.pt")
    out = lidpm(documented(cmd.key)).output
    said = {line.split(":")[0] for line in out.splitlines()}
    assert {w.strip() for w in cmd.comment.split(",")} <= said, out
    scan, _ = toy_scene(20000, seed=0)  # 2,000 points 10-25 m from the sensor
    kitti.write_bin(here / "scan.bin", scan * 12.0)
    lidpm(documented("complete scan.bin --out out/ --checkpoint lidpm.pt", {"--cond-points": "300", "--steps": "1"}))
    assert (here / "out/ply/scan.ply").is_file()
    assert json.loads((here / "out/complete.json").read_text())["checkpoint"].endswith("lidpm.pt")
