import os
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from reloc.paths import CONF_DIR


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path, monkeypatch):
    """Every test caches rendered benchmarks and decoded frames under its own tmp folder."""
    monkeypatch.setenv("RELOC_CACHE", str(tmp_path / "reloc-cache"))
    monkeypatch.setenv("WANDB_MODE", os.environ.get("WANDB_MODE", "offline"))
    monkeypatch.delenv("WANDB_API_KEY", raising=False)


def compose_train(overrides: list[str], out: Path):
    """The real training config with test-sized settings, outputs under ``out``."""
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose(
            "train",
            overrides=[
                "experiment=smoke",
                f"paths.output_root={out}",
                "trainer.enable_progress_bar=false",
                "trainer.enable_model_summary=false",
                *overrides,
            ],
        )
