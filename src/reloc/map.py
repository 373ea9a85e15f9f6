"""``python -m reloc.map [data=...] [refine.map.*=...] [out=...]``: build the scene map of a dataset's training
frames (:func:`reloc.refine.frames.map_of`), or find it in the cache; prints what it holds."""

import logging
import shutil
from pathlib import Path

import hydra
from hydra.utils import instantiate
from omegaconf import DictConfig

from reloc.common.cli import errors_logged, task_overrides
from reloc.common.paths import CONF_DIR
from reloc.experiment.config_check import check_added_keys
from reloc.refine.frames import build_refiner, map_of
from reloc.refine.scene_map import MapError

log = logging.getLogger("reloc.map")


@hydra.main(config_path=str(CONF_DIR), config_name="map", version_base="1.3")
def main(cfg: DictConfig) -> int:
    with errors_logged(log, MapError, FileNotFoundError, PermissionError, ValueError):
        check_added_keys(task_overrides())
        refiner = build_refiner(cfg.refine)
        if refiner is None:
            raise ValueError("refine=none: no map settings to build with (use refine=gicp, the default)")
        scene, path = map_of(instantiate(cfg.data, _recursive_=False), refiner)
        if cfg.out:
            shutil.copyfile(path, Path(cfg.out).expanduser())
        m = scene.meta
        print(f"\nmap {path}{f' (copied to {cfg.out})' if cfg.out else ''}: {m['points']} points from {m['frames']} of "
              f"{m['frames_total']} training frames (skipped: {m['skipped']}), {m['keypoints']} keypoints, "
              f"{m['settings']['voxel']} m voxels, built in {m['build_s']} s\n", flush=True)
        return int(m["points"])


if __name__ == "__main__":
    main()
