"""``formctl export POLICY --format npz|onnx --out FILE``: a residual policy that runs without torch."""

from __future__ import annotations

import argparse
from pathlib import Path

from formctl.errors import ConfigError
from formctl.registry import CONTROLLERS, resolve
from formctl.rl.export import FORMATS


def _exportable() -> list[str]:
    """Registered controllers that are trained residual policies (the torch ones)."""
    return sorted(n for n, target in CONTROLLERS.items() if target.startswith("formctl.rl.residual:"))


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``export``."""
    p = sub.add_parser("export", help="export a residual policy to .npz (numpy) or .onnx (onnxruntime), no torch needed to run it")
    p.add_argument("policy", help=f"registered policy ({', '.join(_exportable())}) or a .pt/.npz policy file")
    p.add_argument("--format", default=None, choices=FORMATS, help="npz or onnx (default: from the --out suffix)")
    p.add_argument("--out", required=True, help="file to write, ending in .npz or .onnx")
    p.add_argument("--name", default=None, help="corrector name stored in the file (default: the policy's)")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Export ``args.policy``, read the file back and print how closely it matches the source."""
    from formctl.rl.export import export_policy, max_residual_difference
    from formctl.rl.exported import load_policy_file

    if args.policy in CONTROLLERS:
        if args.policy not in _exportable():
            raise ConfigError(f"policy: {args.policy!r} is not a trained residual policy; choose from {', '.join(_exportable())}")
        source = resolve("controller", args.policy)
    elif Path(args.policy).is_file():
        source = load_policy_file(args.policy)
    else:
        raise ConfigError(
            f"policy: {args.policy!r} is neither a registered residual policy ({', '.join(_exportable())}) "
            "nor an existing policy file"
        )
    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise ConfigError(f"--out: {out} already exists; pass --overwrite or choose another file")
    export_policy(source, out, args.format, name=args.name)
    try:
        exported = load_policy_file(out)
    except ConfigError as exc:  # e.g. onnxruntime missing: the file is written, only the check is skipped
        print(f"wrote {out} ({out.stat().st_size} bytes); not read back: {exc}")
        return 0
    diff = max_residual_difference(source, exported)
    print(f"wrote {out} ({out.stat().st_size} bytes, {exported.name!r}); "
          f"max |residual difference| to the source on 4 random scenarios: {diff:.1e} (m/s, rad/s)")
    return 0
