"""The run's video: the recorded pictures of the cell, captioned, encoded to MP4 (H.264).

Encoding goes through imageio-ffmpeg's bundled ffmpeg, so no system ffmpeg is needed.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from plans.errors import LayupError

#: Playback rate, frames per second: at 2 pictures per cell second, five times real time.
PLAYBACK_FPS = 10


def encode_video(frames: list[dict], out: Path, fps: int = PLAYBACK_FPS,
                 progress: Callable[[float], None] | None = None) -> Path:  # fmt: skip
    """Write ``frames`` (``frames/index.jsonl`` rows with ``path``) to ``out`` as MP4."""
    try:
        import imageio_ffmpeg
    except ImportError:
        raise LayupError("the run's video needs imageio-ffmpeg (pip install imageio-ffmpeg)"
                         ) from None
    from PIL import Image, ImageDraw

    if not frames:
        raise LayupError("no pictures of the cell to make a video of")
    first = np.asarray(Image.open(frames[0]["path"]).convert("RGB"))
    h, w = first.shape[:2]
    tmp = out.with_name(out.name + ".part.mp4")
    writer = imageio_ffmpeg.write_frames(str(tmp), (w - w % 2, h - h % 2), fps=fps,
                                         codec="libx264", pix_fmt_out="yuv420p",
                                         macro_block_size=2, quality=6)  # fmt: skip
    writer.send(None)
    try:
        for k, f in enumerate(frames):
            im = Image.open(f["path"]).convert("RGB").resize((w, h))
            if f.get("caption"):
                draw = ImageDraw.Draw(im)
                draw.rectangle((0, 0, w, 16), fill=(0, 0, 0))
                draw.text((4, 2), str(f["caption"]), fill=(255, 255, 255))
            writer.send(np.ascontiguousarray(np.asarray(im)[: h - h % 2, : w - w % 2]))
            if progress is not None:
                progress((k + 1) / len(frames))
    finally:
        writer.close()
    tmp.replace(out)
    return out
