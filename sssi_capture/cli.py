"""The ``sssi`` command line: simulate, stack, serve, expose, status, abort, config, demo."""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from .flags import FLAG_NAMES, align_to_arg, explain, non_negative_int, positive_float, positive_int, seconds_arg

# pydantic is imported by the commands that need it: the client verbs start faster.


def _die(msg: str, code: int = 2) -> None:
    print(f"sssi: error: {msg}", file=sys.stderr)
    raise SystemExit(code)


def _writable_folder(folder: Path, fix: str = "make it writable or choose another -o") -> None:
    """The output folder is there and a file can be made in it; else one error (exit 2)."""
    from .output import check_writable

    if not folder.exists():
        _die(f"output folder {folder} does not exist; create it first")
    try:
        check_writable(folder)
    except OSError as e:
        _die(f"output folder {folder} cannot be written ({e.strerror or e}); {fix}")


# --------------------------------------------------------------------------- simulate
#: SimConfig's fields by the `sssi simulate` flags that set them, for its errors.
SIMULATE_FLAGS = {"n_frames": "--frames", "exposure_s": "--exposure-s", "interval_s": "--interval-s",
                  "width": "--width", "height": "--height", "bit_depth": "--bit-depth", "shake_px": "--shake-px",
                  "shake_deg": "--shake-deg", "photons_full": "--photons", "read_noise_e": "--read-noise",
                  "sprite_speed_px_s": "--sprite-speed", "rotator_dps": "--rotator-dps",
                  "star_drift_px_s": "--star-drift", "star_rotation_dps": "--field-rotation-dps",
                  "star_slew_frame": "--slew-frame"}


def cmd_simulate(a: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from .sim.scene import SimConfig
    from .sim.burst import write_burst

    try:
        cfg = SimConfig(width=a.width, height=a.height, color=a.color, bit_depth=a.bit_depth, encoding=a.encoding,
                        n_frames=a.frames, exposure_s=a.exposure_s, interval_s=a.interval_s, shake_px=a.shake_px,
                        shake_deg=a.shake_deg, photons_full=a.photons, read_noise_e=a.read_noise,
                        sprite=a.sprite or a.pan, pan=a.pan,
                        sprite_speed_px_s=a.sprite_speed, rotator=a.rotator, rotator_dps=a.rotator_dps, water=a.water,
                        seed=a.seed, stars=a.stars, star_drift_px_s=tuple(a.star_drift), star_rotation_dps=a.field_rotation_dps,
                        star_slew_frame=a.slew_frame)
    except ValidationError as e:
        _die("bad simulation settings: " + explain(e, SIMULATE_FLAGS))
    from .progress import Progress

    out = Path(a.out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        _die(f"output folder {out} cannot be written ({e.strerror or e}); choose another folder")
    _writable_folder(out, "choose another folder")
    try:
        with Progress(cfg.n_frames, quiet=a.quiet, stage="rendering") as prog:
            write_burst(cfg, Path(a.out_dir), truths=not a.no_truth, progress=lambda d, t: prog.update(d, t))
    except FileExistsError as e:
        _die(str(e))
    print(Path(a.out_dir).resolve())
    return 0


# --------------------------------------------------------------------------- stack
#: The result's format, by the -o suffix.
OUTPUT_SUFFIXES = {".tif": "tiff", ".tiff": "tiff", ".fits": "fits", ".fit": "fits", ".fts": "fits"}


def _replay_count(cam, a: argparse.Namespace) -> int | None:
    """Frames the replay will deliver (a folder's files, a video's frame count), capped by
    --max-frames. A video's count is its container's estimate: for the progress bar only."""
    if cam.files:
        n = len(range(a.start, len(cam.files), a.step))
    else:
        import cv2

        cap = cv2.VideoCapture(str(cam.path))
        total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        cap.release()
        n = len(range(a.start, total, a.step)) if total > 0 else None
    if a.max_frames is not None:
        n = a.max_frames if n is None else min(n, a.max_frames)
    return n


def _resolve_timing(cam, a: argparse.Namespace, mode: str) -> dict:
    """Each frame's exposure: from the flag, burst.json or EXIF when any says (they always win),
    else estimated from the burst's own motion blur (only worth it when there is a fill to use it).
    Tells the replay camera, and returns what the sidecar records."""
    from .timing import TimingConfig, estimate_duty

    exposure, source = cam.known_exposure()
    period = cam.period_s()
    info: dict = {"source": source, "exposure_s": exposure, "frame_period_s": round(period, 9)}
    if exposure is not None:  # the replay already uses it (per frame, where the files differ)
        return info
    info["exposure_s"] = period  # the replay's default: back to back, no gap to fill
    if mode == "off":
        info["why"] = "not stated; not estimated (no blur fill to use it)"
        return info
    probe = cam.reader()
    with probe:  # seven consecutive source frames, one period apart (three triples), past damaged files
        burst = probe.frames(n_frames=21)
        try:
            frames = _undamaged_run(burst, 7)
        finally:
            burst.close()
    cfg = TimingConfig()
    est = estimate_duty(frames, cfg)
    info["estimate"] = est.to_dict()
    if est.duty is not None and est.confidence >= cfg.min_confidence:
        exposure = min(1.0, max(est.duty, 0.01)) * period
        cam.use_exposure(exposure)
        info.update(source="estimated", exposure_s=exposure, duty=est.duty, confidence=est.confidence)
        print(f"sssi: exposure not stated (no --exposure-s, burst.json or EXIF): estimated from the burst's "
              f"motion blur as {est.duty:.2f} of the frame period ({exposure * 1e3:.1f} ms at {1 / period:.3g} fps; "
              f"confidence {est.confidence:.2f}, {est.outlines} outlines); give --exposure-s to override",
              file=sys.stderr)
    else:
        info["why"] = est.why
        gaps = (f"; with --step {a.step} the frames stacked are {a.step} periods apart, so the fill has "
                f"{a.step - 1} of them to fill") if a.step > 1 else ""
        print(f"sssi: exposure not stated and not estimated ({est.why}): each frame taken as exposed for the "
              f"source's whole frame period (back to back){gaps}; give --exposure-s if they were not",
              file=sys.stderr)
    return info


def _undamaged_run(frames, want: int) -> list:
    """The first ``want`` consecutive frames none of which is damaged (a damaged file is a
    placeholder the stacker rejects; the estimate needs frames one period apart), else the
    longest such run the frames hold."""
    best: list = []
    run: list = []
    for f in frames:
        run = [] if f.metadata.get("corrupt") else run + [f]
        best = run if len(run) > len(best) else best
        if len(best) == want:
            break
    return best


def _record_timing(sidecar: str, timing: dict) -> None:
    """Add the timing's origin to a written sidecar (atomically, like every write)."""
    import json

    from .output import write_json

    path = Path(sidecar)
    side = json.loads(path.read_text())
    side["timing"] = timing
    write_json(path, side)


def _denoise_note(dn: dict) -> str:
    """The summary line's word on --denoise (nothing when it was off)."""
    if dn.get("mode", "off") == "off":
        return ""
    if dn.get("applied"):
        return f"; denoise auto (applied, mean strength {max(dn.get('mean_strength') or [0]):.2f})"
    return f"; denoise auto (not applied: {dn.get('why')})"


def cmd_stack(a: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from .capture import Exposure, ExposureFailed, ExposureRequest, PipelineConfig
    from .drivers.base import CameraError
    from .drivers.fake import ReplayCamera
    from . import faults
    from .frames import StageFailed, StopReason
    from .install import MissingPackage
    from .output import OutputError, safe_output_base
    from .stacker import StackConfig
    from .calibrate import Calibration, CalibrationConfig, CalibrationError

    kappa = _kappa(a, "merge", "mean", "kappa-sigma")
    out = Path(a.output)
    fmt = OUTPUT_SUFFIXES.get(out.suffix.lower())
    if fmt is None:
        _die(f"output {out} must end in .tiff (linear TIFF) or .fits (FITS); a .jpg preview and a .json sidecar "
             "are written beside it")
    _writable_folder(out.parent)  # before the burst is read and stacked, not after
    if Path(a.input).is_dir():
        from .drivers.cardfolder import is_result, list_burst_files

        _not_a_frame(out, Path(a.input), [f for f in list_burst_files(Path(a.input)) if not is_result(f)])
    name = out.stem
    if a.no_blur and a.blur_fill not in (None, "off"):
        _die(f"--no-blur and --blur-fill {a.blur_fill} ask for two things: give one of them")
    mode = "off" if a.no_blur else a.blur_fill or "auto"
    cam = ReplayCamera(a.input, fps=a.fps, exposure_s=a.exposure_s, step=a.step, encoding=a.encoding,
                       start=a.start, max_frames=a.max_frames, raw=a.raw)
    try:
        safe_output_base(out.parent, name, a.overwrite, source=a.input)
        if fmt == "fits":
            from .metadata import require_fits

            require_fits()
        faults.check("driver_open")
        cam.open()
        n_frames = _replay_count(cam, a)
        if n_frames == 0:
            _die(f"--start {a.start} is past the last frame of {a.input}")
        period = 1.0 / cam.fps
        if a.exposure_s and n_frames != 1 and a.exposure_s > 1.01 * period:  # (1 %: timestamp jitter)
            said = {"metadata": "the files' capture times", "default": "assumed: nothing gives the frames' times",
                    "flags": "--fps", "video": "the video's rate"}.get(cam.timing.get("times"), cam.timing.get("times"))
            _die(f"--exposure-s {a.exposure_s:g} is longer than the frame period ({period:.4g} s at {cam.fps:.4g} fps, "
                 f"{said}): no frame is exposed longer than the time to the next; give --exposure-s of at most "
                 f"{period:.4g}, or --fps for the frames' real rate")
        timing = _resolve_timing(cam, a, mode)
        # A video runs until it ends (or --max-frames): its container's count may be short.
        limit = n_frames if cam.files else (a.max_frames or 100_000)
        req = ExposureRequest(n_frames=limit or 100_000, blur_fill=mode, name=name, overwrite=a.overwrite,
                              bits=a.bits, denoise=a.denoise)
        calib = CalibrationConfig(dark=a.dark, bias=a.bias, flat=a.flat, hot_pixels=not a.no_hot_pixels)
        config = PipelineConfig(stack=StackConfig(model=a.model, raw=a.raw, merge=a.merge, merge_kappa=kappa,
                                                  align_to=a.align_to),
                                calibration=calib, output_format=fmt, output_suffix=out.suffix)
        if calib.any:  # the masters against each other and against the first frame, before any work
            cal = Calibration.load(calib)
            if cam.files:
                for w in cal.check_file(cam.files[a.start] if a.start < len(cam.files) else cam.files[0],
                                        a.raw == "half"):
                    print(f"sssi: warning: {w}", file=sys.stderr)
        for w in cam.warnings:
            print(f"sssi: warning: {w}", file=sys.stderr)
        t = cam.timing
        if t:
            print(f"sssi: timing from {t['times']}, exposure from {t['exposure']} ({t['fps']:g} fps)", file=sys.stderr)
    except (OutputError, CalibrationError) as e:
        _die(str(e))
    except ValidationError as e:
        _die(explain(e, {**FLAG_NAMES, "n_frames": "--max-frames", "calibration.dark": "--dark",
                         "calibration.bias": "--bias", "calibration.flat": "--flat",
                         "merge_kappa": "--kappa"}))
    except CameraError as e:
        _die(str(e))
    except MissingPackage as e:  # the install's fault, not the input's: the pip that mends it
        _die(str(e), 1)
    except Exception as e:  # a bug while opening the input: one line naming the stage
        _die(str(StageFailed("driver_open", e)), 1)

    from .progress import Progress

    prog = Progress(n_frames, quiet=a.quiet)

    def emit(kind: str, p: dict) -> None:
        if kind == "progress":
            prog.update(p["frames"], extra=f"{p['accepted']} accepted")
        else:
            prog.on_event(kind, p)

    try:
        with cam, prog:
            outcome = Exposure(cam, req, out.parent, config, emit).run()
    except ExposureFailed as e:
        interrupted = e.summary.get("stop_reason") == StopReason.INTERRUPTED.value
        errs = e.summary.get("errors") or []
        if not interrupted and (e.reason == "unsupported" or errs and "stage" not in errs[0]
                                and errs[0].get("code") == "camera_error"):
            _die(str(e) if e.reason == "unsupported" else errs[0]["message"])  # the input's fault, as at its open
        _die(("interrupted before any frame was stacked; nothing written" if interrupted else str(e)),
             130 if interrupted else 1)
    except KeyboardInterrupt:  # a second Ctrl-C while finishing
        print("\nsssi: interrupted while writing; nothing written", file=sys.stderr)
        return 130
    except CameraError as e:
        _die(str(e))
    s = outcome.summary
    errs = s.get("errors") or []
    if "sidecar" in outcome.paths:
        _record_timing(outcome.paths["sidecar"], timing)
    fill = s["blur_fill"]
    from .slew_words import segments_note

    print(f"sssi: {s['frames_accepted']} of {s['frames_seen']} frames stacked{segments_note(s)}"
          + (f", {s['frames_rejected']} rejected" if s["frames_rejected"] else "")
          + f"; blur fill {fill.get('mode')}" + (" (applied)" if fill.get("applied") else
                                                 " (not applied: " + fill["why"] + ")" if fill.get("why") else "")
          + _denoise_note(s.get("denoise") or {}), file=sys.stderr)
    _say_calibration_and_merge(s)
    if outcome.stop_reason == StopReason.INTERRUPTED:
        print(f"sssi: interrupted: wrote the partial result of the {s['frames_accepted']} frames stacked so far",
              file=sys.stderr)
        print(outcome.paths[fmt])
        return 130
    if outcome.stop_reason != StopReason.COMPLETE:
        print(f"sssi: error: {errs[0]['message'] if errs else outcome.stop_reason.value}; wrote the partial result "
              f"of the {s['frames_accepted']} frames stacked before it", file=sys.stderr)
        print(outcome.paths[fmt])
        return 1
    print(outcome.paths[fmt])
    return 0


def _say_calibration_and_merge(s: dict) -> None:
    """One line each on stderr for calibration and outlier rejection, when they ran."""
    c = s.get("calibration")
    if c:
        scales = [v for v in (c.get("dark_scale") or {}).values() if v != 1.0]
        scale = ", dark scaled x" + ", ".join(f"{v:g}" for v in scales) if scales else ""
        used = ", ".join(k for k in ("bias", "dark", "flat") if c[k])
        print(f"sssi: calibrated {c['frames_calibrated']} frames ({used}"
              f"{scale}; {c['hot_pixels']} hot pixels corrected)"
              + (f"; {c['frames_refused']} refused" if c["frames_refused"] else ""), file=sys.stderr)
    m = s.get("merge") or {}
    if m.get("rule", "mean") != "mean":
        print(f"sssi: {m['rule']}: {m['samples_rejected']} samples rejected ({m['rejected_fraction']:.2%})"
              + (f"; {m['pixels_not_judged']} pixels seen by fewer than {m['min_frames']} frames keep the mean"
                 if m["pixels_not_judged"] else ""), file=sys.stderr)


def _not_a_frame(out: Path, src: Path, frames: list[Path]) -> None:
    """Refuse an ``-o`` that is one of the input's own ``frames`` (16-bit TIFF frames, a dark named
    as the master): ``--overwrite`` replaced the frame with the result made from it."""
    if out.exists() and out.resolve() in {f.resolve() for f in frames}:
        _die(f"-o {out} is one of the frames of {src}: a result is never written over its frames; choose "
             "another name or folder")


def _kappa(a: argparse.Namespace, flag: str, plain: str, clipping: str) -> float:
    """``--kappa`` (3 unless given), refused beside a ``--merge``/``--rule`` that clips nothing: it
    would be ignored, and the result taken for a clipped one."""
    if a.kappa is not None and getattr(a, flag) == plain:
        _die(f"--kappa {a.kappa:g} is for a rule that clips outliers: add --{flag} {clipping}, or leave --kappa out "
             f"(--{flag} {plain} clips nothing)")
    return 3.0 if a.kappa is None else a.kappa


# --------------------------------------------------------------------------- master
def cmd_master(a: argparse.Namespace) -> int:
    from .calibrate import CalibrationError, build_master, is_master_file, write_master
    from .drivers.cardfolder import list_burst_files, no_frames_message
    from .install import MissingPackage
    from .metadata import require_fits

    kappa = _kappa(a, "rule", "median", "kappa-sigma")
    src = Path(a.input)
    if not src.exists():
        _die(f"{src}: no such folder (give the folder holding the {a.kind} frames)")
    if not src.is_dir():
        _die(f"{src} is a file: give the folder holding the {a.kind} frames")
    files = list_burst_files(src)
    if not files:  # a session folder above Darks/, Flats/: name them rather than count 0 frames
        _die(no_frames_message(src))
    out = Path(a.output)
    if out.suffix.lower() not in (".fits", ".fit", ".fts"):
        _die(f"output {out} must end in .fits (masters are FITS float32)")
    _writable_folder(out.parent)  # before the frames are read, not after
    masters = [f for f in files if is_master_file(f)]  # made into its frames' folder: not one more frame
    files = [f for f in files if f not in masters]
    _not_a_frame(out, src, files)
    said = [f.name for f in masters if not (out.exists() and f.resolve() == out.resolve())]
    if said:
        print(f"sssi: warning: left out, masters (by their FITS header): {', '.join(said)}", file=sys.stderr)
    try:
        if out.exists() and not a.overwrite:
            raise CalibrationError(f"{out} exists; give --overwrite to replace it")
        require_fits()  # the master is written by astropy: said before its frames are read
        master, info = build_master(files, a.kind, a.rule, kappa, bias=a.bias, dark=a.dark,
                                    raw_half_size=a.raw == "half")
        write_master(out, master, info, overwrite=a.overwrite)
    except CalibrationError as e:
        _die(str(e))
    except MissingPackage as e:
        _die(str(e), 1)
    if info.get("warning"):  # a flat with its bias still in it: said even with -q, as it is made
        print(f"sssi: warning: {info['warning']}", file=sys.stderr)
    if not a.quiet:
        exp = f", {info['exposure_s']:g} s" if info.get("exposure_s") else ""
        print(f"sssi: master {a.kind} from {info['frames']} frames ({info['rule']}{exp}, {info['layout']}"
              f"{', ' + str(info['samples_rejected']) + ' samples rejected' if a.rule == 'kappa-sigma' else ''})",
              file=sys.stderr)
    print(out.resolve())
    return 0


# --------------------------------------------------------------------------- service verbs
class _OneCamera(argparse.Action):
    """``serve --camera`` given once: argparse kept the last of two without a word."""

    def __call__(self, parser, namespace, value, option_string=None):
        first = getattr(namespace, self.dest, None)
        if first is not None:
            parser.error(f"{option_string} given twice ({first} and {value}): one daemon serves one camera; "
                         f"serve the second with its own sockets: sssi serve --camera {value} "
                         "--bind ipc:///tmp/sssi-2.cmd --events ipc:///tmp/sssi-2.events (and --connect/--events "
                         "on the client)")
        setattr(namespace, self.dest, value)


def cmd_serve(a: argparse.Namespace) -> int:
    from sssi_capture.service.daemon import main as serve_main

    return serve_main(a)


def cmd_client(a: argparse.Namespace) -> int:
    from sssi_capture.service.client import cli_main

    return cli_main(a)


def cmd_demo(a: argparse.Namespace) -> int:
    from sssi_capture.service.demo import run_demo

    return run_demo(a)


EXIT_CODES = """exit codes:
  0    done (the result's path is the last line on stdout)
  1    failed: the camera, the daemon or a stage failed (a partial result's path is still printed)
  2    bad usage: a wrong flag, value or setting (the message names it)
  130  interrupted (Ctrl-C); a partial result's path is printed if one was written
  141  the reader of stdout went away (`sssi config list | head -3`), as for a tool SIGPIPE ends"""


def _output_flags(p: argparse.ArgumentParser, default) -> None:
    p.add_argument("-q", "--quiet", action="store_true", default=default, help="no progress output")
    p.add_argument("-v", "--verbose", action="count", default=default,
                   help="more log output (-v info, -vv debug); `serve -v` logs at debug")


def _setup_logging(verbose: int) -> None:
    if not verbose:
        return
    import logging

    h = logging.StreamHandler(sys.stderr)
    h.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger("sssi")
    root.handlers[:] = [h]
    root.setLevel(logging.INFO if verbose == 1 else logging.DEBUG)


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    p = argparse.ArgumentParser(prog="sssi", description="Synthetic Shutter Speed Imaging: hand-held long exposures.",
                                epilog=EXIT_CODES, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"sssi-capture {__version__}")
    _output_flags(p, argparse.SUPPRESS)
    # The same flags after the command (`sssi stack DIR -o r.tiff -q`); SUPPRESS keeps a value given before it.
    common = argparse.ArgumentParser(add_help=False)
    _output_flags(common, argparse.SUPPRESS)
    _sub = p.add_subparsers(dest="cmd", required=True)

    class _Sub:  # every command gets -q and -v
        @staticmethod
        def add_parser(name, **kw):
            return _sub.add_parser(name, parents=[common, *kw.pop("parents", [])], **kw)

    sub = _Sub()

    s = sub.add_parser("simulate", help="write a simulated hand-held burst plus truth images")
    s.add_argument("out_dir")
    s.add_argument("--width", type=int, default=640)
    s.add_argument("--height", type=int, default=480)
    s.add_argument("--frames", type=int, default=12)
    s.add_argument("--exposure-s", type=float, default=0.01)
    s.add_argument("--interval-s", type=float, default=0.04)
    s.add_argument("--shake-px", type=float, default=6.0)
    s.add_argument("--shake-deg", type=float, default=0.3)
    s.add_argument("--photons", type=float, default=4000.0, help="electrons at full scale (light level)")
    s.add_argument("--read-noise", type=float, default=3.0, help="read noise, electrons")
    s.add_argument("--sprite", action="store_true", help="a sprite moving in a line")
    s.add_argument("--sprite-speed", type=float, default=400.0, help="px/s")
    s.add_argument("--pan", action="store_true", help="the camera follows the sprite (a panning shot; implies --sprite); "
                   "the truth is then also truth_tracking.tiff")
    s.add_argument("--rotator", action="store_true", help="a rotating disc (the paper's rotation stage)")
    s.add_argument("--rotator-dps", type=float, default=90.0)
    s.add_argument("--water", action="store_true", help="a patch of fast non-rigid motion")
    s.add_argument("--color", action="store_true")
    s.add_argument("--bit-depth", type=int, default=8, choices=[8, 12, 16])
    s.add_argument("--encoding", choices=["srgb", "linear"], default=None)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--no-truth", action="store_true", help="skip rendering the truth images")
    s.add_argument("--stars", choices=["dim", "bright"], default=None,
                   help="a star field on a mount instead of a hand-held scene (truth: burst.json's true_transforms)")
    s.add_argument("--star-drift", type=float, nargs=2, default=(0.0, 0.0), metavar=("DX", "DY"),
                   help="star field drift, px/s (a polar-misaligned mount)")
    s.add_argument("--field-rotation-dps", type=float, default=0.0, help="star field rotation, degrees/s (alt-az)")
    s.add_argument("--slew-frame", type=int, default=None, help="star field: a different field from this frame on")
    s.set_defaults(func=cmd_simulate)

    s = sub.add_parser("stack", help="stack a folder of frames or a video into a synthetic long exposure")
    s.add_argument("input", help="folder of PNG/TIFF/JPEG/RAW/FITS frames, or a video file")
    s.add_argument("-o", "--output", required=True,
                   help="OUT.tiff (linear TIFF, ICC + EXIF) or OUT.fits; also writes OUT.jpg and OUT.json")
    s.add_argument("--blur-fill", choices=["off", "paper", "auto"], default=None,
                   help="fill the gaps between frames with motion blur (default auto: where things move)")
    s.add_argument("--no-blur", action="store_true", help="same as --blur-fill off")
    s.add_argument("--denoise", choices=["off", "auto"], default="off",
                   help="auto: a final filter set by the noise the burst measured (low light); off by default")
    s.add_argument("--model", choices=["euclidean", "affine", "homography", "auto"], default="euclidean",
                   help="motion model; homography for wide-angle hand-held bursts (pitch and yaw); auto picks "
                        "the simplest that fits as well")
    s.add_argument("--align-to", type=align_to_arg, default="background", metavar="background|subject|subject:X,Y,W,H",
                   help="register to the background (moving things blur; default), or to a moving subject, which "
                        "stays sharp while the background streaks (a pan): 'subject' finds the largest moving "
                        "region, 'subject:X,Y,W,H' takes that box of the first frame (pixels)")
    s.add_argument("--fps", type=positive_float, default=None,
                   help="source frame rate (default: burst.json, the files' capture times, the video, or 30)")
    s.add_argument("--exposure-s", type=seconds_arg, default=None,
                   help="exposure of each frame, 1/100, 0.01, 10ms or 2\" (default: burst.json, the files' ExposureTime/EXPTIME; else estimated "
                        "from the burst's motion blur; else 1/fps)")
    s.add_argument("--raw", choices=["half", "full"], default="half",
                   help="RAW decode: half-size (fast, default) or LibRaw's full demosaic")
    s.add_argument("--step", type=positive_int, default=1, help="use every step-th frame")
    s.add_argument("--start", type=non_negative_int, default=0, help="first frame index to use")
    s.add_argument("--max-frames", type=positive_int, default=None)
    s.add_argument("--encoding", choices=["srgb", "linear"], default=None,
                   help="override: 8-bit files and video are sRGB, 16-bit are linear by default")
    s.add_argument("--bits", type=int, choices=[16, 32], default=32,
                   help="sample format of the TIFF or FITS: 32 float (default), 16 unsigned (1.0 -> 65535)")
    s.add_argument("--overwrite", action="store_true")
    s.add_argument("--merge", choices=["mean", "kappa-sigma", "winsorized"], default="mean",
                   help="mean (default; moving things are signal) or per-pixel outlier rejection (satellite "
                        "trails, cosmic rays, hot pixels that wander with the shake)")
    s.add_argument("--kappa", type=positive_float, default=None,
                   help="kappa-sigma/winsorized: clip at this many sigma (default 3)")
    s.add_argument("--dark", default=None, help="master dark (sssi master dark), subtracted before registration")
    s.add_argument("--bias", default=None, help="master bias (needed to scale a dark of another exposure)")
    s.add_argument("--flat", default=None, help="master flat, normalised per colour and divided")
    s.add_argument("--no-hot-pixels", action="store_true", help="no cosmetic correction of the dark's hot pixels")
    s.set_defaults(func=cmd_stack)

    s = sub.add_parser("master", help="build a master bias, dark or flat from a folder of calibration frames")
    s.add_argument("kind", choices=["dark", "bias", "flat"])
    s.add_argument("input", help="folder of FITS, RAW or 16-bit PNG/TIFF calibration frames")
    s.add_argument("-o", "--output", required=True, help="MASTER.fits")
    s.add_argument("--rule", choices=["median", "kappa-sigma"], default="median", help="per-pixel combination")
    s.add_argument("--kappa", type=positive_float, default=None,
                   help="kappa-sigma: clip at this many sigma (default 3)")
    s.add_argument("--bias", default=None, help="flats: master bias subtracted from each flat")
    s.add_argument("--dark", default=None, help="flats: master dark at the flats' exposure (instead of the bias)")
    s.add_argument("--raw", choices=["half", "full"], default="half", help="RAW decode, as for stack")
    s.add_argument("--overwrite", action="store_true")
    s.set_defaults(func=cmd_master)

    s = sub.add_parser("serve", help="run the daemon beside a camera")
    s.add_argument("--camera", default=None, action=_OneCamera,
                   help="fake | gphoto[:MODEL] | aravis[:ID] | v4l2[:/dev/videoN]")
    s.add_argument("--config", default=None, help="TOML settings file")
    s.add_argument("--bind", default=None, help="command endpoint (default ipc:// in the runtime folder)")
    s.add_argument("--events", default=None, help="event endpoint")
    s.add_argument("--output-dir", default=None)
    s.add_argument("--pid-file", default=None)
    s.add_argument("--http", default=None, metavar="HOST:PORT",
                   help="serve the live-view page (e.g. 127.0.0.1:8080; beyond loopback needs http_token)")
    s.set_defaults(func=cmd_serve)

    from sssi_capture.service.client import add_client_parsers

    add_client_parsers(sub, cmd_client)

    s = sub.add_parser("demo", help="start the daemon on the simulated camera, take one exposure, stop")
    s.add_argument("--out", default="out/demo", help="where the result goes")
    s.add_argument("--seconds", type=float, default=0.48)
    s.set_defaults(func=cmd_demo)
    return p


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(argv)
    except ModuleNotFoundError as e:  # a dependency this install lacks: its pip, not a traceback
        from .install import missing_dependency

        said = missing_dependency(e)
        if said is None:
            raise
        print(f"sssi: error: {said}", file=sys.stderr)
        return 1


def _main(argv: list[str] | None) -> int:
    os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")
    args = build_parser().parse_args(argv)
    args.quiet = bool(getattr(args, "quiet", False))
    args.verbose = int(getattr(args, "verbose", 0) or 0)
    if args.cmd != "serve":  # the daemon logs JSON lines of its own
        _setup_logging(args.verbose)
    try:
        rc = int(args.func(args) or 0)
        sys.stdout.flush()  # here, where a closed pipe is caught, not at exit
        return rc
    except KeyboardInterrupt:
        print("\nsssi: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader went away (`sssi status | head -1`): what it wanted it has. As a tool SIGPIPE ends.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    sys.exit(main())
