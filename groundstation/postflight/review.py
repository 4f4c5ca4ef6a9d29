"""``groundstation review FLIGHT_FOLDER``: open the flight's Rerun recording in the Rerun viewer.

The viewer is the ``rerun`` binary that rerun-sdk installs beside the interpreter (.venv/bin/rerun;
else the one on PATH). Before anything is opened the recording is checked with ``rerun rrd verify``
(headless; a damaged file is refused). If the flight was analysed (``groundstation analyze``), the
report's path and the overall tracking cost are printed too.

Without a display (neither DISPLAY nor WAYLAND_DISPLAY set) no viewer can open: the command says so
and prints what to run instead: copy the folder to a machine with a display and run
``rerun flight.rrd`` there, or serve it to a browser (``rerun --web-viewer flight.rrd``), or take a
headless screenshot (``--screenshot OUT.png``: a ``rerun --headless --renderer vulkan`` viewer driven
by rerun's ViewerClient, with the time cursor at the flight's end; it needs a Vulkan driver such
as Debian's mesa-vulkan-drivers). ``make screenshot`` regenerates the README's picture this way.

Exit codes: 0 the viewer ran and was closed (or the screenshot was written); 2 nothing could be shown
here (no display, or the viewer / screenshot failed: the message says why and what to run instead);
8 missing flight folder, missing or damaged flight.rrd, or no rerun binary.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from groundstation.exit_codes import ExitCode
from groundstation.recording import log_folder


class ReviewError(Exception):
    """A flight folder or recording that cannot be reviewed (exit 8)."""

    exit_code = ExitCode.BAD_FILE


@dataclass(frozen=True)
class ReviewTarget:
    folder: Path
    rrd: Path
    rerun: Path


def rerun_binary() -> Path:
    """The Rerun executable of this environment (``rrd_file.rerun_cli``)."""
    from groundstation.recording import rrd_file

    try:
        return Path(rrd_file.rerun_cli())
    except rrd_file.RrdFileError as exc:
        raise ReviewError(f"no rerun binary ({exc})") from None


def has_display(env=None) -> bool:
    """Can the viewer's window open here (``live_view.has_display``)?"""
    from groundstation.recording import live_view

    return live_view.has_display(env)


def locate(folder: str | os.PathLike) -> ReviewTarget:
    folder = Path(folder)
    if not folder.is_dir():
        raise ReviewError(f"{folder}: no such flight folder")
    rrd = folder / log_folder.RRD_NAME
    if not rrd.is_file():
        raise ReviewError(
            f"{folder}: no {log_folder.RRD_NAME} (the mission logged with rerun: false, or the recording never started)"
        )
    return ReviewTarget(folder=folder, rrd=rrd, rerun=rerun_binary())


def verify(target: ReviewTarget, timeout_s: float = 60.0) -> None:
    """``rerun rrd verify``: ReviewError (exit 8) when the file is damaged."""
    try:
        out = subprocess.run(
            [str(target.rerun), "rrd", "verify", str(target.rrd)], capture_output=True, text=True, timeout=timeout_s
        )
    except (OSError, subprocess.SubprocessError) as exc:
        raise ReviewError(f"cannot run {target.rerun} rrd verify: {exc}") from None
    if out.returncode != 0:
        why = (out.stderr or out.stdout).strip().splitlines()
        raise ReviewError(
            f"{target.rrd}: damaged Rerun recording (rerun rrd verify: "
            f"{why[-1] if why else 'exit ' + str(out.returncode)})"
        )


def instructions(target: ReviewTarget) -> str:
    """What to run where there is a display (or a browser, or a Vulkan driver)."""
    name = target.folder.name
    return "\n".join(
        [
            "no display here (DISPLAY and WAYLAND_DISPLAY are unset): the Rerun viewer cannot open.",
            "Instead, either:",
            f"  - copy the folder to a machine with a display (e.g. scp -r {target.folder} laptop:) and run there:",
            f"      rerun {name}/{target.rrd.name}      (pip install rerun-sdk==0.41.* gives the same viewer)",
            f"  - serve it to a browser: {target.rerun} --web-viewer {target.rrd}   (open the printed URL; "
            f"forward the port over ssh if remote)",
            "  - take a headless screenshot (needs a Vulkan driver, e.g. mesa-vulkan-drivers):",
            f"      groundstation review {target.folder} --screenshot {target.folder / 'rerun.png'}",
            f"  - or read the analysis: groundstation analyze {target.folder}  ->  {target.folder / 'report.md'}",
        ]
    )


def analysis_line(folder: Path) -> str | None:
    p = folder / "analysis.json"
    if not p.is_file():
        return None
    try:
        a = json.loads(p.read_text())
        o = a.get("overall", {})
        if o.get("usable_windows"):
            return (
                f"analysis: g = {o['g']:.4g} over {o['usable_windows']} window(s), RMS position error "
                f"{o['rms_position_m']:.3f} m; report {folder / 'report.md'}"
            )
        return f"analysis: no usable window; report {folder / 'report.md'}"
    except (OSError, ValueError, KeyError, TypeError):
        return None


SCREENSHOT_SIZE = "1600x1000"


def screenshot_command(target: ReviewTarget, port: int, size: str = SCREENSHOT_SIZE) -> list[str]:
    """The headless viewer the screenshot is taken in (Vulkan: mesa's lavapipe will do)."""
    return [
        str(target.rerun),
        "--headless",
        "--renderer",
        "vulkan",
        "--window-size",
        size,
        "--port",
        str(port),
        "--bind",
        "127.0.0.1",
        "--hide-welcome-screen",
    ]


# The viewer's start-up notices (software rasterizer, graphics backend) fade after a few seconds:
# the screenshot waits them out so that the picture shows the flight, not the notices.
_NOTICES_S = 8.0


class ScreenshotError(Exception):
    """The headless screenshot could not be taken (exit 2: nothing shown here; the message says why)."""


def _flight_end_s(rrd: Path) -> float:
    """The last flight_time of the recording's setpoint timing (the flight's end) [s]."""
    from groundstation.recording import rrd_file

    t, _ = rrd_file.rrd_column(rrd, rrd_file.ENT_TIMING)
    return float(t[-1]) if len(t) else 0.0


def take_screenshot(target: ReviewTarget, out: Path, size: str = SCREENSHOT_SIZE, timeout_s: float = 120.0) -> Path:
    """A PNG of the flight as an operator sees it in the viewer: the default blueprint, the time
    cursor at the flight's end (so the 3D view holds the whole flown path and every window).

    A headless viewer (``rerun --headless --renderer vulkan``) on a free loopback port is driven
    through rerun's ViewerClient: open the .rrd, set the time, wait out the start-up notices, save
    the screenshot, quit. ScreenshotError when any step fails (no Vulkan adapter, a viewer that
    does not answer)."""
    import time

    from rerun.experimental import ViewerClient

    from groundstation.recording import live_view, rrd_file

    out = Path(out).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    end_s = _flight_end_s(target.rrd)
    port = live_view.free_port()
    log_path = out.with_suffix(".viewer.log")
    with open(log_path, "wb") as log:
        viewer = subprocess.Popen(
            screenshot_command(target, port, size), stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT
        )
    try:
        if not live_view.wait_listening(live_view.LOOPBACK, port, timeout_s, viewer):
            if viewer.poll() is None:
                raise ScreenshotError(f"the headless viewer did not answer within {timeout_s:g} s")
            text = log_path.read_text(errors="replace")
            raise ScreenshotError(
                "no Vulkan graphics adapter (install a Vulkan driver, e.g. mesa-vulkan-drivers)"
                if "adapter" in text.lower()
                else f"the headless viewer exited {viewer.returncode} (its output: {log_path})"
            )
        try:
            client = ViewerClient.connect(f"rerun+http://127.0.0.1:{port}/proxy")
            t_open = time.monotonic()
            client.open(str(target.rrd.resolve()))
            client.set_time(rrd_file.FLIGHT_TIME, duration=end_s, play_state="paused")
            time.sleep(max(0.0, _NOTICES_S - (time.monotonic() - t_open)))
            client.save_screenshot(str(out))
        except Exception as exc:
            raise ScreenshotError(f"the headless viewer failed: {type(exc).__name__}: {exc}") from None
    finally:
        viewer.terminate()
        try:
            viewer.wait(10)
        except subprocess.TimeoutExpired:
            viewer.kill()
    if not out.is_file():
        raise ScreenshotError(f"the viewer wrote no {out}")
    log_path.unlink(missing_ok=True)
    return out


def add_review_arguments(parser) -> None:
    """``groundstation review FLIGHT_FOLDER [--screenshot PNG] [--no-verify] [--print-command]``."""
    parser.description = (
        __doc__.split("\n\n")[0] + " Exit 0 shown, 2 not shown here (no display: prints "
        "what to run instead), 8 missing or damaged flight.rrd."
    )
    parser.add_argument("folder", metavar="FLIGHT_FOLDER", help="logs/<UTC>_<mission>/")
    parser.add_argument(
        "--screenshot",
        metavar="PNG",
        help="write a headless screenshot instead of opening the viewer (needs a Vulkan driver)",
    )
    parser.add_argument("--no-verify", action="store_true", help="skip `rerun rrd verify`")
    parser.add_argument(
        "--print-command", action="store_true", help="print the viewer command and exit 0 without running it"
    )


def run_review(args, env=None) -> int:
    try:
        target = locate(args.folder)
        if not getattr(args, "no_verify", False):
            verify(target)
    except ReviewError as exc:
        print(f"groundstation review: {exc}", file=sys.stderr)
        return exc.exit_code
    line = analysis_line(target.folder)
    if line:
        print(line)
    else:
        print(f"not analysed yet: groundstation analyze {target.folder}")
    if getattr(args, "screenshot", None):
        out = Path(args.screenshot)
        if getattr(args, "print_command", False):
            print(" ".join(screenshot_command(target, 0)) + "   (port 0: a free one; driven by rerun's ViewerClient)")
            return ExitCode.OK
        try:
            take_screenshot(target, out)
        except (ScreenshotError, OSError) as exc:
            print(f"groundstation review: screenshot failed: {exc}", file=sys.stderr)
            return ExitCode.USAGE
        print(f"screenshot: {out}")
        return ExitCode.OK
    cmd = [str(target.rerun), str(target.rrd)]
    if getattr(args, "print_command", False):
        print(" ".join(cmd))
        return ExitCode.OK
    if not has_display(env):
        print(instructions(target), file=sys.stderr)
        return ExitCode.USAGE
    try:
        res = subprocess.run(cmd)
    except OSError as exc:
        print(f"groundstation review: cannot start the viewer: {exc}", file=sys.stderr)
        return ExitCode.USAGE
    if res.returncode != 0:
        print(f"groundstation review: the viewer exited with {res.returncode}", file=sys.stderr)
        return ExitCode.USAGE
    return ExitCode.OK
