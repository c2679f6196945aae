"""``dfpe annotate``: the viser app, plugged into the ``dfpe`` CLI through an entry point."""

from __future__ import annotations

import logging
from pathlib import Path

import typer



def register(app: typer.Typer) -> None:
    @app.command("annotate")
    def annotate(
        project: Path = typer.Argument(..., help="Project folder (a plain folder like sample_data/ works)."),
        port: int = typer.Option(8080, "--port", "-p", help="Port to serve on."),
        host: str = typer.Option("127.0.0.1", "--host", help="Interface to bind; anything but loopback needs accounts (dfpe users)."),
        user: str = typer.Option(None, "--user", help="Loopback token mode: your name in the app (default: the OS user)."),
        certfile: Path = typer.Option(None, "--certfile", help="TLS certificate (PEM) to serve https/wss."),
        keyfile: Path = typer.Option(None, "--keyfile", help="TLS private key (PEM), unless it is in --certfile."),
        origin: list[str] = typer.Option([], "--origin", help="Another exact origin allowed (a reverse proxy's https://name)."),
        model: str = typer.Option("default", "--model", "-m", help="Pre-annotation model: 'default' (or 'default-v1': the shipped weights), a model registered in "
                                  "the project (dfpe models), a DFPE checkpoint, or an Ultralytics YOLO-pose .onnx/.pt."),
        device: str = typer.Option("cpu", "--device", help="Where the model runs: cpu or cuda."),
        verify: bool = typer.Option(True, "--verify/--no-verify", help="Judge each proposal with the model's fruit verifier, where it has one "
                                    "(off for blurred or washed-out photos; the Pre-annotate panel switches it too)."),
    ) -> None:
        """Open the annotation app in the browser (label, edit, pre-annotate, see the pose)."""
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
        from dfpe.errors import DfpeError

        from app.server import AnnotateApp

        if device not in ("cpu", "cuda"):
            typer.secho(f"error: --device must be cpu or cuda, got {device!r}", fg=typer.colors.RED, err=True)
            raise typer.Exit(2)
        from app.model_runner import ModelUnavailable

        try:
            server = AnnotateApp(project, host=host, port=port, user=user, certfile=certfile, keyfile=keyfile,
                                 origins=origin, model=model, device=device, verify=verify)
            if model != "default":  # a bad model file is named now, not at the first pre-annotation
                try:
                    typer.echo(f"Pre-annotation model: {server.model.use(model)}")
                except ModelUnavailable as exc:
                    server.project.close()
                    typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
                    raise typer.Exit(2) from None
            server.start()
        except DfpeError as exc:
            typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
            raise typer.Exit(2) from None
        except OSError as exc:
            typer.secho(f"error: cannot serve on {host}:{port}: {exc}", fg=typer.colors.RED, err=True)
            raise typer.Exit(2) from None
        typer.echo(f"DFPE Studio: {server.project.image_count()} images in {server.project.root}")
        if server.gate.mode == "accounts":
            typer.echo(f"Accounts: {len(server.project.users())} users; log in at the page below.")
        typer.echo(f"Open {server.url} in a browser (Ctrl+C to stop).")
        server.serve_forever()
