"""Save the front camera of every task at its initial state, plus one contact sheet of the whole suite.

    python recipes/render_tasks.py out=DIR                 # DIR/<task>.png and DIR/suite.png
    python recipes/render_tasks.py out=DIR variations=all  # DIR/<task>_v<k>.png for every variation
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from nsactor.agents.cli import recipe_main
from nsactor.envs import keys as K
from nsactor.envs import make_env, resolve_tasks
from nsactor.envs.seeding import episode_seeds
from omegaconf import DictConfig
from PIL import Image, ImageDraw


def render_task(task: str, seed: int, camera: str, size: int, variations: str) -> list[tuple[str, np.ndarray, str]]:
    env = make_env(task, cameras=(camera,), image_size=size, nerf_views=0)
    shots = []
    vs = range(env.task.num_variations) if variations == "all" else [None]
    for v in vs:
        env.reset_scene(episode_seeds(seed, task, 1)[0], variation=v)
        rgb = env._camera_observation()[camera, K.RGB].numpy()
        suffix = "" if v is None else f"_v{v}"
        shots.append((f"{task}{suffix}", rgb, env.instruction))
    env.close()
    return shots


def contact_sheet(shots, size: int, cols: int = 4) -> Image.Image:
    rows = (len(shots) + cols - 1) // cols
    label_h = 28
    sheet = Image.new("RGB", (cols * size, rows * (size + label_h)), "white")
    draw = ImageDraw.Draw(sheet)
    for i, (name, rgb, instruction) in enumerate(shots):
        x, y = (i % cols) * size, (i // cols) * (size + label_h)
        sheet.paste(Image.fromarray(rgb), (x, y + label_h))
        draw.text((x + 4, y + 2), name, fill="black")
        draw.text((x + 4, y + 14), instruction[:48], fill=(90, 90, 90))
    return sheet


@recipe_main("render_tasks")
def main(cfg: DictConfig) -> None:
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    shots = []
    for task in resolve_tasks(cfg.tasks):
        shots += render_task(task, int(cfg.seed), cfg.camera, int(cfg.image_size), cfg.variations)
    for name, rgb, _ in shots:
        Image.fromarray(rgb).save(out / f"{name}.png")
    contact_sheet(shots, int(cfg.image_size)).save(out / "suite.png")
    print(f"wrote {len(shots)} images and {out / 'suite.png'}")


if __name__ == "__main__":
    main()
