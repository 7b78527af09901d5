"""The ``potmap`` command line: a thin layer over :mod:`potmap.api`.

Progress bars live here, never in the library.
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

import typer
from typer.core import TyperCommand

from .errors import PotmapError, ValidationError


class _Command(TyperCommand):
    """A command whose usage line names its arguments in capitals (``potmap fit [OPTIONS]
    DATA``), as click does, instead of typer's ``{data}``, and whose help names the models
    registered when it is shown (``{models}``: see :func:`_model_help`)."""

    def format_help(self, ctx, formatter) -> None:
        for param in self.get_params(ctx):
            text = getattr(param, "help", None)
            if text and "{models}" in text:
                param.help = _model_help(text, self.name or "")
        super().format_help(ctx, formatter)

    def collect_usage_pieces(self, ctx) -> list[str]:
        pieces = [self.options_metavar] if self.options_metavar else []
        for param in self.get_params(ctx):
            if param.param_type_name == "argument":
                param.metavar = param.metavar or (param.name or "").upper()
                name = param.metavar + ("..." if param.nargs != 1 else "")
                pieces.append(name if param.required else f"[{name}]")
        return pieces


class _App(typer.Typer):
    """Typer app whose commands use :class:`_Command`. Help is plain text (no rich markup),
    so that units such as ``[m]`` and extras such as ``potmap[ros]`` print as written."""

    def __init__(self, **kwargs) -> None:
        super().__init__(rich_markup_mode=None, **kwargs)

    def command(self, *args, cls=None, **kwargs):
        return super().command(*args, cls=cls or _Command, **kwargs)


app = _App(add_completion=False, no_args_is_help=True,
           help="potmap: probabilistic occupancy maps from 2-D LIDAR.")


def _version(value: bool) -> None:
    if value:
        from importlib.metadata import PackageNotFoundError, version

        try:
            typer.echo(f"potmap {version('potmap')}")
        except PackageNotFoundError:  # a bare checkout, not installed
            typer.echo("potmap (not installed: version unknown)")
        raise typer.Exit()


@app.callback()
def _main(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                       help="print the version and exit")) -> None:
    """potmap: probabilistic occupancy maps from 2-D LIDAR."""

FORMAT_HELP = ("input format (default: from the extension): carmen, bhm-csv, kitti, carla, "
               "potmap, rosbag")
# ROS bag inputs (.bag, ROS 2 bag folder, .mcap): shared by every command that reads a dataset
SCAN_TOPIC = typer.Option(None, "--scan-topic",
                          help="bags: the sensor_msgs/LaserScan topic (needed if several)")
POSE_TOPIC = typer.Option(None, "--pose-topic",
                          help="bags: a nav_msgs/Odometry or geometry_msgs/PoseStamped topic "
                          "for the poses (default: /tf and /tf_static)")
FIXED_FRAME = typer.Option(None, "--fixed-frame",
                           help="bags: the world frame (default: the root of the tf tree)")
# Foxglove live view (potmap[foxglove]): shared by fit and transfer
LIVE = typer.Option(False, "--live", help="serve the scans and the growing map to Foxglove "
                    "(WebSocket on 127.0.0.1; needs potmap[foxglove])")
LIVE_PORT = typer.Option(None, "--port", help="with --live: the port (default 8765; 0: any)")
LIVE_HZ = typer.Option(None, "--live-hz", help="with --live: the most maps per second [1/s] "
                       "(default 2)")
LIVE_LINGER = typer.Option(None, "--live-linger", help="with --live: how long to serve the "
                           "final map after the fit [s] (default: until Ctrl-C)")
LIVE_RECORD = typer.Option(None, "--record", help="with --live: also write the stream to "
                           "FILE.mcap")


def _live(live: bool, port, hz, linger, record) -> dict | None:
    given = {k: v for k, v in (("--port", port), ("--live-hz", hz), ("--live-linger", linger),
                               ("--record", record)) if v is not None}
    if not live:
        if given:
            raise ValidationError(f"{', '.join(given)} apply with --live; add --live")
        return None
    from .api import check_live

    try:
        return check_live({"port": 8765 if port is None else port,
                           "hz": 2.0 if hz is None else hz, "linger": linger, "record": record,
                           "notify": lambda msg: typer.echo(msg, err=True)})
    except ValidationError as exc:  # named as the user wrote it
        msg = str(exc)
        for key, opt in (("hz", "--live-hz"), ("linger", "--live-linger"), ("port", "--port"),
                         ("record", "--record")):
            if msg.startswith((f"{key} ", f"{key}=")):
                raise ValidationError(opt + msg[len(key):]) from None
        raise


# what a command turns into one 'error:' line and exit status 2
_ERRORS = (PotmapError, OSError)


def _fail(exc: Exception) -> None:
    if isinstance(exc, OSError) and not isinstance(exc, PotmapError):
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        msg = f"{where}{exc.strerror or exc}"
    else:
        msg = str(exc)
    typer.secho(f"error: {' '.join(msg.split())}", fg=typer.colors.RED, err=True)
    raise typer.Exit(2)


def _check(command: str, **options) -> dict:
    """The command's options checked before any data is read (exit status 2 on a bad one)."""
    from .api import check_command_options

    try:
        return check_command_options(command, **options)
    except _ERRORS as exc:
        _fail(exc)


def _load(path: Path, fmt: str | None, scan_topic: str | None = None,
          pose_topic: str | None = None, fixed_frame: str | None = None):
    from .api import load_dataset

    return load_dataset(path, fmt, scan_topic=scan_topic, pose_topic=pose_topic,
                        fixed_frame=fixed_frame)


def _progress(total: int, desc: str):
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit="scan", leave=False, file=sys.stderr,
                disable=total < 20)


def _Steps():
    """One line of progress per step on stderr (spinner, bar, elapsed time)."""
    from ._steps import Steps

    return Steps()


def _table(header: list[str], rows: list[list[str]]) -> None:
    """An aligned table on stdout (numbers right-aligned)."""
    from rich import box
    from rich.console import Console
    from rich.table import Table

    t = Table(*header, box=box.SIMPLE_HEAD, show_edge=False, pad_edge=False)
    for c in t.columns[1:]:
        c.justify = "right"
    for r in rows:
        t.add_row(*r)
    Console(soft_wrap=True).print(t)


def _follow(bar):
    """A ``progress(done, total)`` callback that moves ``bar`` to ``done`` of ``total`` (the
    library's total may differ from the guess the bar was made with: the training scans of a
    split, the regions of an ABHM), so that the bar ends at 100 %."""
    def progress(done: int, total: int) -> None:
        if bar.total != total:
            bar.reset(total=total)
        bar.update(done - bar.n)
        if done == total:
            bar.refresh()  # show the 100 % state even when it comes within tqdm's mininterval

    return progress


def _int_list(option: str, text: str) -> list[int]:
    """``"1,2,4"`` as ``[1, 2, 4]``; anything else is a ValidationError naming ``option``."""
    parts = [p.strip() for p in text.split(",")]
    try:
        return [int(p) for p in parts]
    except ValueError:
        bad = next((p for p in parts if not p.lstrip("+-").isdigit()), text)
        what = "an empty entry" if not bad else f"{bad!r} is not an integer"
        raise ValidationError(f"{option} takes comma-separated integers (e.g. 1,2,4,8), got "
                              f"{text!r} ({what})") from None


#: the model options the command line sets (fit and evaluate), by their flags
_MODEL_FLAGS = {"hinge_spacing": "--hinge-spacing", "lengthscale": "--lengthscale",
                "prior_var": "--prior-var", "resolution": "--resolution"}


def _model_choices(command: str) -> tuple[str, ...]:
    """What ``--model`` of ``command`` takes: the registered models (fit: those it fits)."""
    from .api import model_names

    return model_names(fittable=command == "fit")


def _model_help(text: str, command: str) -> str:
    """``text`` with ``{models}`` filled in: the models ``--model`` of ``command`` takes, each
    with its few words, from the model registry (so the help lists what is registered)."""
    from .api import model_spec

    models = [n + (f" ({model_spec(n).help})" if model_spec(n).help else "")
              for n in _model_choices(command)]
    listed = models[0] if len(models) == 1 else f"{', '.join(models[:-1])} or {models[-1]}"
    return text.format(models=listed)


def _model_params(command: str, model: str, **given) -> dict:
    """The model options given on the command line, routed to ``model`` by its registration:
    one it does not take ends the command with an error naming the flag, the model and what
    it takes (an unknown model is left to the command's own check, which names it)."""
    params = {k: v for k, v in given.items() if v is not None}
    if not params or model not in _model_choices(command):
        return params
    from .api import model_options

    takes = model_options(model)
    bad = [_MODEL_FLAGS[k] for k in params if k not in takes]
    if bad:
        here = [_MODEL_FLAGS[k] for k in given if k in takes]
        _fail(ValidationError(
            f"--model {model} does not take {', '.join(bad)} ({model}'s options: "
            f"{', '.join(takes) or 'none'}; on the command line: {', '.join(here) or 'none'})"))
    return params


@app.command()
def demo(out: Path = typer.Option(Path("potmap-demo"), help="output folder"),
         quick: bool = typer.Option(False, help="a smaller run for a first look (fewer scans, BHM source, no ABHM)"),
         seed: int = typer.Option(0, help="random seed")) -> None:
    """Map simulated town2 from atoms of town1 (POT, RePOT) against BHM and ABHM."""
    from .api import run_demo

    try:
        with _Steps() as steps:
            res = run_demo(out, quick=quick, seed=seed, stage=steps.step,
                           progress=lambda name, done, total: steps.update(done, total))
    except _ERRORS as exc:
        _fail(exc)
    _table(["model", "AUC", "NLL", "ACC"],
           [[name, f"{m['auc']:.4f}", f"{m['nll']:.4f}", f"{m['acc']:.4f}"]
            for name, m in res.metrics.items()])
    typer.echo(f"report:      {res.report}")
    typer.echo(f"metrics:     {res.metrics_json}")
    typer.echo(f"kernel map:  {res.kernel_map}")
    typer.echo(f"atoms:       {res.atoms}")
    typer.echo(f"figures in:  {res.out_dir}")


@app.command()
def fit(data: Path = typer.Argument(..., help="dataset file"),
        out: Path = typer.Option(..., "--out", help="model file to write (.npz)"),
        model: str = typer.Option("bhm", help="model: {models}"),
        fmt: str = typer.Option(None, "--format", help=FORMAT_HELP),
        hinge_spacing: float = typer.Option(None, help="BHM hinge spacing [m]"),
        lengthscale: float = typer.Option(None, help="BHM RBF lengthscale [m]"),
        prior_var: float = typer.Option(None, help="BHM prior weight variance"),
        free_density: float = typer.Option(None, help="free points per metre of beam [1/m]"),
        free_range: float = typer.Option(
            None, help="free length [m] credited to a beam with no return (default: the "
                       "scan's reach, the 90 % quantile of its hit ranges; capped at the "
                       "scan's max range; 0 drops such beams)"),
        seed: int = typer.Option(0, help="random seed of the free-point sampler"),
        scan_topic: str = SCAN_TOPIC, pose_topic: str = POSE_TOPIC,
        fixed_frame: str = FIXED_FRAME,
        live: bool = LIVE, port: int = LIVE_PORT, live_hz: float = LIVE_HZ,
        live_linger: float = LIVE_LINGER, record: Path = LIVE_RECORD) -> None:
    """Fit a map on a whole dataset and save it."""
    from .api import fit_dataset

    params = _model_params("fit", model, hinge_spacing=hinge_spacing, lengthscale=lengthscale,
                           prior_var=prior_var)
    _check("fit", model=model, params=params, format=fmt, free_density=free_density,
           free_range=free_range)
    bar = None
    try:
        live_opts = _live(live, port, live_hz, live_linger, record)
        ds = _load(data, fmt, scan_topic, pose_topic, fixed_frame)
        bar = _progress(len(ds) if hasattr(ds, "scans") else 0, "fit")

        def advance(done: int, total: int) -> None:
            if bar.total != total:  # ABHM counts regions, not scans
                bar.unit = "region"
                bar.reset(total=total)
                bar.update(done - 1)
            bar.update(1)

        saved: list[Path] = []
        if live_opts is not None:  # saved before the final map lingers, however that ends

            def on_final(est) -> None:
                bar.close()
                saved.append(est.save(out))
            live_opts["on_final"] = on_final
        est = fit_dataset(ds, model, params=params, free_density=free_density,
                          free_range=free_range, random_state=seed, progress=advance,
                          live=live_opts)
        bar.close()
        path = saved[0] if saved else est.save(out)
    except _ERRORS as exc:
        if bar is not None:
            bar.close()
        _fail(exc)
    typer.echo(f"wrote {path}")


@app.command()
def evaluate(data: Path = typer.Argument(..., help="dataset file"),
             model: str = typer.Option("bhm", help="model: {models}"),
             atoms: Path = typer.Option(None, help="atom dictionary file (pot, repot)"),
             protocol: str = typer.Option(
                 "beams", help="held-out protocol: beams, blocks, sparse or forward"),
             keep_every: int = typer.Option(
                 None, help="sparse: train on every K-th non-test beam (default 8)"),
             horizon: int = typer.Option(
                 None, help="forward: scans scored after each checkpoint (default 10)"),
             checkpoints: int = typer.Option(
                 None, help="forward: number of checkpoints (default 10)"),
             at: str = typer.Option(
                 None, "--at", metavar="N,N,...", help="forward: score the map after exactly "
                 "these numbers of scans seen, comma-separated and increasing (e.g. 1,2,4,8); "
                 "instead of --checkpoints"),
             seed: int = typer.Option(0, help="seed of the split"),
             fmt: str = typer.Option(None, "--format", help=FORMAT_HELP),
             hinge_spacing: float = typer.Option(None, help="BHM hinge spacing [m]"),
             lengthscale: float = typer.Option(None, help="BHM RBF lengthscale [m]"),
             prior_var: float = typer.Option(None, help="BHM prior weight variance"),
             resolution: float = typer.Option(None, help="OctoMap resolution [m]"),
             as_json: bool = typer.Option(False, "--json", help="print one JSON object"),
             plot_calibration: Path = typer.Option(
                 None, "--plot-calibration", help="also draw the reliability diagram (PNG)"),
             scan_topic: str = SCAN_TOPIC, pose_topic: str = POSE_TOPIC,
             fixed_frame: str = FIXED_FRAME) -> None:
    """Fit on the training beams and score ACC, AUC, NLL and ECE on the held-out beams."""
    from .api import check_output_file, check_protocol_options
    from .api import evaluate as run
    from .api import plot_calibration as draw_calibration

    bar = None
    params = _model_params("evaluate", model, hinge_spacing=hinge_spacing,
                           lengthscale=lengthscale, prior_var=prior_var, resolution=resolution)
    used = _check("evaluate", model=model, params=params, format=fmt, atoms=atoms)
    try:
        at_list = None if at is None else _int_list("--at", at)
        check_protocol_options(protocol, keep_every=keep_every, horizon=horizon,
                               checkpoints=checkpoints, at=at_list)
        if plot_calibration is not None:
            check_output_file("--plot-calibration", plot_calibration)
        ds = _load(data, fmt, scan_topic, pose_topic, fixed_frame)
        n = len(ds.scans) if hasattr(ds, "scans") else 0
        bar = _progress(n, f"{model} fit")
        res = run(ds, model, protocol=protocol, seed=seed, params=params,
                  keep_every=keep_every, horizon=horizon, checkpoints=checkpoints,
                  at=at_list, progress=_follow(bar), atoms=atoms)
    except _ERRORS as exc:
        if bar is not None:
            bar.close()
        _fail(exc)
    if bar.n != bar.total:  # a model fitted without per-scan steps (knn) ends at 100 % too
        _follow(bar)(bar.total, bar.total)
    bar.close()
    if plot_calibration is not None:
        try:
            draw_calibration(res, plot_calibration)
        except _ERRORS as exc:
            _fail(exc)
    if as_json:
        d = res.as_dict()
        d["params"] = {**used, **(d.get("params") or {})}  # the defaults it used, not only those given
        typer.echo(json.dumps(d))
    else:
        typer.echo(f"{res.model} on {data} ({res.protocol}, seed {res.seed}): "
                   f"ACC {res.acc:.4f}  AUC {res.auc:.4f}  NLL {res.nll:.4f}  "
                   f"ECE {res.ece:.4f}  "
                   f"(balanced ACC {res.acc_balanced:.4f}  NLL {res.nll_balanced:.4f}; "
                   f"{res.n_train} train / {res.n_test} test points, median test-train "
                   f"distance {res.test_train_distance_median_m:.3f} m; "
                   f"{res.fit_ms_per_scan_median:.2f} ms per scan median, "
                   f"{res.query_us_per_point:.2f} us per query point)")
        if res.protocol == "forward":
            for c in res.per_checkpoint:
                auc = "n/a (one class)" if c["auc"] is None else f"{c['auc']:.4f}"
                typer.echo(f"  after {c['at']} scans: ACC {c['acc']:.4f}  AUC {auc}  "
                           f"NLL {c['nll']:.4f}  ECE {c['ece']:.4f}  ({c['n_test']} test points)")


@app.command()
def plot(model_file: Path = typer.Argument(..., help="model file"),
         out: Path = typer.Option(..., "--out", help="PNG to write"),
         resolution: float = typer.Option(None, help="raster cell size [m]"),
         area: tuple[float, float, float, float] | None = typer.Option(
             None, metavar="XMIN YMIN XMAX YMAX", help="area to draw [m]"),
         kernels: bool = typer.Option(False, help="draw kernel centres and widths")) -> None:
    """Plot a model's probability and standard deviation maps."""
    from .api import plot_model_file

    _check("plot", resolution=resolution, area=None if not area or area[0] is None else area)
    try:
        with _Steps() as steps:
            steps.step(f"plot {model_file.name}")
            path = plot_model_file(model_file, out,
                                   area=None if not area or area[0] is None else area,
                                   resolution=resolution, kernels=kernels)
    except _ERRORS as exc:
        _fail(exc)
    typer.echo(f"wrote {path}")


@app.command()
def info(model_file: Path = typer.Argument(..., help="potmap file or tile-store folder")
         ) -> None:
    """Print what a potmap file holds (JSON): a model, an atom dictionary, a scan file, a tile
    store, an exported raster or occupancy grid."""
    from .api import describe_file

    try:
        typer.echo(json.dumps(describe_file(model_file), indent=2, default=str))
    except _ERRORS as exc:
        _fail(exc)


@app.command()
def simulate(world: str = typer.Option("town1", help="preset: town1, town2 or indoor"),
             scans: int = typer.Option(200, help="number of scans"),
             beams: int = typer.Option(None, help="beams per scan (default: the preset's)"),
             seed: int = typer.Option(0, help="random seed"),
             dynamic: int = typer.Option(0, help="number of moving agents"),
             out: Path = typer.Option(..., "--out", help="scan file to write (.npz)")) -> None:
    """Simulate a LIDAR drive through a generated world and save the scans."""
    from .api import simulate_to_file

    _check("simulate", world=world, n_scans=scans, n_beams=beams, dynamic=dynamic)
    try:
        path, seq = simulate_to_file(out, world, n_scans=scans, n_beams=beams, seed=seed,
                                     dynamic=dynamic)
    except _ERRORS as exc:
        _fail(exc)
    typer.echo(f"wrote {len(seq)} scans to {path}")


@app.command("plot-world")
def plot_world_cmd(scan_file: Path = typer.Argument(..., help="simulated scan file"),
                   out: Path = typer.Option(..., "--out", help="PNG to write")) -> None:
    """Draw a simulated world, its route and a few scans."""
    from .api import plot_world_file

    try:
        path = plot_world_file(scan_file, out)
    except _ERRORS as exc:
        _fail(exc)
    typer.echo(f"wrote {path}")


@app.command()
def convert(data: Path = typer.Argument(..., help="scan dataset (CARMEN log, KITTI npz, bag, ...)"),
            out: Path = typer.Option(..., "--out", help="output: NAME.bag (ROS 1), NAME.mcap or a "
                                     "folder (ROS 2 bag), NAME.npz (potmap scan file)"),
            fmt: str = typer.Option(None, "--format", help=FORMAT_HELP),
            storage: str = typer.Option("mcap", help="storage of a ROS 2 bag folder: mcap or "
                                        "sqlite3"),
            scan_topic: str = SCAN_TOPIC, pose_topic: str = POSE_TOPIC,
            fixed_frame: str = FIXED_FRAME) -> None:
    """Convert scans to a ROS bag (LaserScan on /scan, poses on /tf) or a potmap scan file."""
    from .api import convert_dataset

    _check("convert", format=fmt, storage=storage)
    try:
        seq = _load(data, fmt, scan_topic, pose_topic, fixed_frame)
        path = convert_dataset(seq, out, storage=storage)
    except _ERRORS as exc:
        _fail(exc)
    typer.echo(f"wrote {len(seq)} scans to {path}")


@app.command()
def export(map_file: Path = typer.Argument(..., help="model file or tile-store folder"),
           fmt: str = typer.Option("pgm", "--format",
                                   help="pgm (ROS map_server), png, npz, grid, mcap (a ROS 2 "
                                   "nav_msgs/OccupancyGrid; needs potmap[ros]), foxglove (a "
                                   "foxglove.Grid of p_occupied and std in MCAP; needs "
                                   "potmap[foxglove])"),
           out: Path = typer.Option(..., "--out", help="output path (pgm: PATH.pgm + PATH.yaml; "
                                    "mcap: PATH.mcap)"),
           resolution: float = typer.Option(None, help="cell size [m]"),
           area: tuple[float, float, float, float] | None = typer.Option(
               None, metavar="XMIN YMIN XMAX YMAX", help="area to export [m]"),
           mode: str = typer.Option("trinary", help="ROS map mode: trinary or scale"),
           std_threshold: float = typer.Option(0.2, help="cells with a larger std (of the probability) are unknown")
           ) -> None:
    """Export a map for ROS map_server (PGM + YAML), as PNG, npz, an OccupancyGrid array or an
    OccupancyGrid message in an MCAP file (Foxglove, ros2 bag play)."""
    from .api import export_file

    _check("export", format=fmt, resolution=resolution, mode=mode, std_threshold=std_threshold,
           area=None if not area or area[0] is None else area)
    try:
        files = export_file(map_file, out, fmt, resolution=resolution,
                            area=None if not area or area[0] is None else area, mode=mode,
                            std_threshold=std_threshold)
    except _ERRORS as exc:
        _fail(exc)
    for f in files:
        typer.echo(f"wrote {f}")


atoms_app = _App(help="Dictionaries of atoms for parameter transport.",
                        no_args_is_help=True)
app.add_typer(atoms_app, name="atoms")


@atoms_app.command("build")
def atoms_build(sources: list[Path] = typer.Argument(..., help="source scan datasets"),
                out: Path = typer.Option(..., "--out", help="dictionary file to write (.npz)"),
                source_model: str = typer.Option("abhm", help="source model: bhm or abhm"),
                map_file: list[Path] = typer.Option(None, "--map",
                                                    help="saved map of each source (skips fitting)"),
                n_atoms: int = typer.Option(6, help="number of atoms"),
                fmt: str = typer.Option(None, "--format", help=FORMAT_HELP),
                seed: int = typer.Option(0, help="random seed"),
                scan_topic: str = SCAN_TOPIC, pose_topic: str = POSE_TOPIC,
                fixed_frame: str = FIXED_FRAME) -> None:
    """Build an atom dictionary from source datasets (fits only the regions atoms need)."""
    from .api import build_atom_dictionary

    _check("atoms build", source_model=source_model, n_atoms=n_atoms, format=fmt)
    try:
        with _Steps() as steps:
            seqs = []
            for p in sources:
                steps.step(f"load {p.name}")
                seqs.append(_load(p, fmt, scan_topic, pose_topic, fixed_frame))
            steps.step("build the dictionary" if map_file else
                       f"fit {source_model} where atoms need it; build the atoms")
            atoms = build_atom_dictionary(seqs, maps=map_file or None,
                                          source_model=source_model, n_atoms=n_atoms,
                                          random_state=seed)
            path = atoms.save(out)
    except _ERRORS as exc:
        _fail(exc)
    typer.echo(f"wrote {len(atoms)} atoms to {path}")


@app.command()
def transfer(target: Path = typer.Argument(..., help="target scan dataset"),
             atoms: Path = typer.Option(..., "--atoms", help="atom dictionary file"),
             out: Path = typer.Option(..., "--out", help="kernel map file to write (.npz)"),
             refine: str = typer.Option(
                 "none", help="RePOT: none (POT), online (the transported weights as the prior "
                 "of a BHM updated scan by scan) or batch (the batch RePOT of the whole "
                 "transported map)"),
             fill_spacing: float = typer.Option(
                 None, help="with --refine batch: add plain BHM kernels on a lattice of this "
                 "spacing [m] where the transport left gaps, e.g. beyond the 20 m sector radius"),
             fmt: str = typer.Option(None, "--format", help=FORMAT_HELP),
             seed: int = typer.Option(0, help="random seed"),
             scheduler: str = typer.Option(
                 None, help="run the scans on Dask: sync, local (threads), processes, or "
                 "tcp://HOST:PORT of a running scheduler (needs potmap[distributed] except sync)"),
             workers: int = typer.Option(2, help="workers of a local / processes cluster"),
             batch_size: int = typer.Option(8, help="scans per Dask task"),
             tiles: Path = typer.Option(None, help="tile-store folder journalling the "
                                        "transported kernels (resumable; city scale)"),
             tile_size: float = typer.Option(None, help="tile edge [m] of a new "
                                             "--tiles store (default 50)"),
             resume: bool = typer.Option(False, help="continue the run already in --tiles"),
             rerun: Path = typer.Option(None, help="also write a rerun recording (.rrd) of "
                                        "scans, kernels and map (needs potmap[rerun])"),
             connect_timeout: float = typer.Option(
                 10.0, help="time [s] to wait for a tcp:// scheduler and its first worker"),
             scan_topic: str = SCAN_TOPIC, pose_topic: str = POSE_TOPIC,
             fixed_frame: str = FIXED_FRAME,
             live: bool = LIVE, port: int = LIVE_PORT, live_hz: float = LIVE_HZ,
             live_linger: float = LIVE_LINGER, record: Path = LIVE_RECORD) -> None:
    """Map a target without training: move the atoms' kernels into every scan (POT/RePOT)."""
    from .api import load_atoms, transfer_dataset

    given = {k: v for k, v in (("fill_spacing", fill_spacing), ("scheduler", scheduler),
                               ("tile_size", tile_size)) if v is not None}
    _check("transfer", format=fmt, workers=workers, batch_size=batch_size, refine=refine,
           connect_timeout=connect_timeout, **given)
    plain = scheduler is None and tiles is None and rerun is None and not resume

    bar = None

    def progress(done: int, total: int) -> None:
        nonlocal bar
        if bar is None:
            bar = _progress(total, "transfer")
        bar.update(done - bar.n)

    try:
        live_opts = _live(live, port, live_hz, live_linger, record)
        ds = _load(target, fmt, scan_topic, pose_topic, fixed_frame)
        saved: list[Path] = []
        if live_opts is not None:  # saved before the final map lingers, however that ends

            def on_final(model) -> None:
                if bar is not None:
                    bar.close()
                if hasattr(model, "hinges"):  # the kernel map (not a tile store)
                    saved.append(model.save(out))
                live_opts["on_final"] = on_final
        res = transfer_dataset(ds, load_atoms(atoms), refine=refine, live=live_opts,
                               scheduler="sync" if scheduler is None else scheduler,
                               n_workers=workers, batch_size=batch_size, tiles=tiles,
                               tile_size=tile_size,
                               resume=resume, rerun=rerun, random_state=seed,
                               connect_timeout=connect_timeout, progress=progress,
                               fill_spacing=fill_spacing)
        path = saved[0] if saved else res.kernel_map.save(out)
    except _ERRORS as exc:
        if bar is not None:
            bar.close()  # before the error line, so that it is not glued to the bar
        _fail(exc)
    finally:
        if bar is not None:
            bar.close()
    if plain:
        typer.echo(f"wrote {len(res.kernel_map)} kernels to {path}")
        return
    typer.echo(f"transferred {res.n_done} scans ({res.n_skipped} already in the tile store) "
               f"in {res.wall_s:.1f} s on {res.n_workers} worker(s), scheduler "
               f"{res.scheduler}, {res.retries} retries")
    if tiles is not None:
        typer.echo(f"tile store {tiles}: {len(res.tiles)} transported kernels, "
                   f"{len(res.tiles.done_scans())} scans")
    if rerun is not None:
        typer.echo(f"wrote the rerun recording {rerun}")
    typer.echo(f"wrote {len(res.kernel_map)} kernels to {path}")


#: ``potmap experiment NAME``: the names (those of potmap.experiments.EXPERIMENTS, tested)
EXPERIMENTS = {
    "carla-parity": "the POT authors' CARLA parameter files scored on their test sets",
    "intra-inter": "POT and RePOT from simulated town1 atoms into town1 and town2",
    "real-transfer": "POT and RePOT from freiburg-079 atoms into the other building logs",
    "instantaneous": "instantaneous maps of dynamic scenes (sliding windows of scans)",
    "per-time-unit": "every model gets the time POT needs per scan",
}
_EXPERIMENT_HELP = ("Re-run one of the paper's experiments: writes a markdown table, figures "
                    "and JSON.\n\n\b\nNAME is one of:\n" + "\n".join(
                        f"  {k:15s} {v}" for k, v in EXPERIMENTS.items()) +
                    "\n\ncarla-parity and real-transfer read ../shared/data (or POTMAP_SHARED_DATA).")


@app.command(help=_EXPERIMENT_HELP)
def experiment(name: str = typer.Argument(..., help="experiment name: " + ", ".join(EXPERIMENTS)),
               out: Path = typer.Option(Path("results"), "--out", help="output folder"),
               tiny: bool = typer.Option(False, help="a tiny configuration (seconds)")) -> None:
    from ._steps import steps_from_log
    from .api import run_experiment

    _check("experiment", name=name)
    try:
        with _Steps() as steps, steps_from_log(steps, "potmap.experiments"):
            steps.step(f"experiment {name}{' (tiny)' if tiny else ''}")
            res = run_experiment(name, out, tiny=tiny)
    except _ERRORS as exc:
        _fail(exc)
    typer.echo(res.table_md)
    for f in res.files:
        typer.echo(f"wrote {f}")
    for s in res.skipped:
        typer.echo(f"skipped: {s}")


def main() -> None:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    app()


if __name__ == "__main__":
    main()
