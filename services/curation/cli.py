"""``curate`` sub-app: a local EgoSmith run without the service (mounted on the ``egosteer`` CLI).

    egosteer curate run CLIP_OR_DIR... --out DIR [--dataset NAME] [--endpoint URL --model NAME]
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import typer

app = typer.Typer(help="Curate egocentric videos into episodes (EgoSmith).", no_args_is_help=True)

@app.callback()
def _group() -> None:
    """Curation commands."""


VIDEO_EXT = (".mp4", ".mov", ".mkv", ".avi", ".webm")


def expand_sources(srcs: list[str]) -> list[str]:
    out: list[str] = []
    for s in srcs:
        if os.path.isdir(s):
            for root, _, files in sorted(os.walk(s)):
                out += [os.path.join(root, f) for f in sorted(files) if f.lower().endswith(VIDEO_EXT)]
        else:
            out.append(s)
    return out


@app.command("run")
def run(
    src: list[str] = typer.Argument(..., help="video files or folders of videos"),
    out: Path = typer.Option(..., "--out", "-o", help="output folder for shards and report.json"),
    dataset: str = typer.Option("default", help="dataset name (IQR statistics are per dataset)"),
    endpoint: str = typer.Option(None, help="OpenAI-compatible base URL for labelling, e.g. http://127.0.0.1:8000/v1"),
    model: str = typer.Option("qwen3.5-vl-plus", help="model name sent to the endpoint"),
    api_key_env: str = typer.Option("EGOSTEER_VLM_API_KEY", help="environment variable holding the endpoint's key"),
    instruction: list[str] = typer.Option(None, help="instruction(s) to use when no endpoint is set"),
    work_long_side: int = typer.Option(960, help="work resolution (longer side)"),
    min_area: float = typer.Option(None, help="hand-box area lower bound (paper: 0.02, calibrated per dataset)"),
    min_hands: int = typer.Option(None, help="valid hands per frame (paper: 2)"),
    detector: str = typer.Option("mediapipe", help="mediapipe or yolo"),
    detector_weights: str = typer.Option(None, help="local path to the YOLO/WiLoR detector.pt"),
    no_native: bool = typer.Option(False, help="ignore native annotations (reconstruct from video)"),
    hfov: float = typer.Option(90.0, help="horizontal FOV guess for clips without intrinsics"),
) -> None:
    """Run all four stages on every clip, then the dataset-wise post-filter; writes shards + report."""
    from dataclasses import replace

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from services.curation.labelling import LabelConfig
    from services.curation.pipeline import Components, PipelineConfig, run_local
    from services.curation.prefilter import PrefilterConfig

    files = expand_sources(src)
    if not files:
        typer.echo("no video files found", err=True)
        raise typer.Exit(2)
    pre = PrefilterConfig()
    if min_area is not None:
        pre = replace(pre, min_area=min_area)
    if min_hands is not None:
        pre = replace(pre, min_hands=min_hands)
    label = LabelConfig(base_url=endpoint, model=model, api_key=os.environ.get(api_key_env)) if endpoint else None
    cfg = PipelineConfig(dataset=dataset, work_long_side=work_long_side, prefilter=pre, detector=detector,
                         detector_weights=detector_weights, label=label, instructions=instruction or None,
                         use_native=not no_native, hfov_deg=hfov)
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  TextColumn("{task.fields[last]}")) as prog:
        task = prog.add_task("curating", total=len(files), last="")

        def progress(path: str, res) -> None:
            c = res.report.clips[0]
            prog.update(task, advance=1, last=f"{os.path.basename(path)}: {c['verdict']} ({len(res.episodes)} ep)")

        report = run_local(files, str(out), cfg, Components(), progress)
    st = report["stages"]
    typer.echo(json.dumps({"episodes": report["episodes"], "hours_in": round(report["hours_in"], 5),
                           "hours_out": round(report["hours_out"], 5), "fps_end_to_end": report["fps_end_to_end"],
                           "kept": {k: v["kept"] for k, v in st.items()},
                           "dropped": {k: v["dropped"] for k, v in st.items() if v["dropped"]}}, indent=1))
    typer.echo(f"report: {out / 'report.json'}")


def main() -> None:
    app()


if __name__ == "__main__":
    main()
