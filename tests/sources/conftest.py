import os
import shutil

import pytest

from curate.sources import EpisodeRef, ListingError, SourceConfig, get_reader
from tests.fixtures import (write_egodex, write_lerobot_v21, write_lerobot_v30, write_roboreward,
                            write_videofolder)

SAMPLES = "/work/shared/samples"


def listing(cfg_or_root, fmt="lerobot", name="ds", **kw):
    cfg = cfg_or_root if isinstance(cfg_or_root, SourceConfig) else SourceConfig(name=name, format=fmt,
                                                                               path=str(cfg_or_root), **kw)
    r = get_reader(cfg)
    items = list(r.list_episodes())
    eps = [x for x in items if isinstance(x, EpisodeRef)]
    errs = [x for x in items if isinstance(x, ListingError)]
    return r, eps, errs


@pytest.fixture(scope="session")
def pristine(tmp_path_factory):
    """Datasets written once per session; copy before corrupting (see ``fresh``)."""
    base = tmp_path_factory.mktemp("pristine")
    out = {
        "v30": write_lerobot_v30(base / "v30", n_episodes=3, fps=30, episodes_per_video_file=2),
        "v30_h264": write_lerobot_v30(base / "v30_h264", n_episodes=3, fps=30, codec="h264",
                                      cameras=("observation.images.top", "observation.images.wrist")),
        "v21": write_lerobot_v21(base / "v21", n_episodes=3, fps=30, chunks_size=2),
        "egodex": write_egodex(base / "egodex"),
        "roboreward": write_roboreward(base / "roboreward"),
        "videofolder": write_videofolder(base / "videofolder"),
        "videofolder_csv": write_videofolder(base / "videofolder_csv", manifest="manifest.csv"),
    }
    return out


@pytest.fixture
def fresh(pristine, tmp_path):
    """``fresh('v21')`` -> a private copy (path) of a pristine dataset, safe to corrupt."""
    def make(key):
        dst = tmp_path / key
        shutil.copytree(pristine[key]["root"], dst, symlinks=True)
        return dst
    return make
