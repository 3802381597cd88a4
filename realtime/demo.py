"""`bodyformer demo`: the bundled speech clip through the whole live path, in real time.

VMC (127.0.0.1:39539) and the WebSocket server with the viewer (http://127.0.0.1:8765/) are on;
at the end a BVH of the motion and a latency summary are written to --out (default demo-out/).
"""
from __future__ import annotations

from pathlib import Path

from bodyformer.model.errors import UserError
from bodyformer.realtime.engine import LiveOptions
from bodyformer.realtime.live import run_engine

DEMO_CLIP = Path(__file__).resolve().parents[1] / "model" / "assets" / "demo.wav"


def add_arguments(parser) -> None:
    parser.add_argument("--out", default="demo-out", help="folder for demo.bvh, demo.jsonl, summary.json (default demo-out, made if missing)")
    parser.add_argument("--loop", action="store_true", help="keep replaying the clip (Ctrl-C stops)")
    parser.add_argument("--ws", default="127.0.0.1:8765", help="WebSocket + viewer HOST:PORT (default 127.0.0.1:8765)")
    parser.add_argument("--vmc", default="127.0.0.1:39539", help="VMC receiver HOST:PORT (default 127.0.0.1:39539)")
    parser.add_argument("--fps", type=int, default=60, choices=(20, 30, 60), help="VMC rate (default 60)")
    parser.add_argument("--checkpoint", help="model file (default: the bundled checkpoint)")
    parser.add_argument("--asr", default="auto", choices=("auto", "whisper", "pocketsphinx", "none"),
                        help="speech recogniser (default auto: Whisper when installed, else pocketsphinx)")


def output_folder(out) -> Path:
    """The --out folder, made if missing, or a one-sentence UserError (a file there, no permission)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} is a file; --out is the folder for demo.bvh, demo.jsonl and "
                        f"summary.json, so give a folder (it is made if missing)")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--out {out}: cannot make the folder ({exc.strerror}); give a folder you can "
                        f"write to") from None
    return out


def run(args) -> int:
    out = output_folder(args.out)
    opts = LiveOptions(input=str(DEMO_CLIP), loop=args.loop, ws=args.ws, vmc=args.vmc, fps=args.fps,
                       checkpoint=args.checkpoint, asr=args.asr, record=str(out / "demo.bvh"),
                       log=str(out / "demo.jsonl"))
    run_engine(opts, out / "summary.json", summary_flag="--out")
    print(f"wrote {out / 'demo.bvh'}, {out / 'demo.jsonl'} and {out / 'summary.json'}")
    return 0
