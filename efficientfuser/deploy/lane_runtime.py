"""The two-lane runtime: a lanes folder (``deploy/lanes.py`` writes it and says how the graph is
cut) run with the main view's lane on the calling thread and the focus view's on a second one,
each stage a single-threaded session, the head on both cores. Same call as
:class:`efficientfuser.deploy.runtime.OnnxModel`; needs onnxruntime, not torch.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from efficientfuser.config import Config, config_from_dict
from efficientfuser.config.yaml_io import read_yaml
from efficientfuser.deploy.fingerprint import NETWORK_KEY, WEIGHTS_KEY, GraphError
from efficientfuser.deploy.session import cpu_session
from efficientfuser.interface import CONFIG_METADATA_KEY, INPUT_NAMES, OUTPUT_NAMES

STAGES = 3
VIEWS = ("main", "focus")
LANES_META = "lanes.yaml"  # written last by the export: a folder without it is not a lanes folder


class _Handover:
    """The maps the two lanes hand each other within one call. A lane that waits for the
    other's map spins (``time.sleep(0)`` releases the GIL and keeps the core awake) instead of
    sleeping on a lock: waking a halted core costs more than a stage's hand-over on a VM."""

    def __init__(self):
        self.maps: dict[object, np.ndarray] = {}
        self.error: BaseException | None = None

    def put(self, key: object, value: np.ndarray) -> None:
        self.maps[key] = value

    def get(self, key: object) -> np.ndarray:
        while key not in self.maps:
            if self.error is not None:
                raise RuntimeError("the focus lane failed") from self.error
            time.sleep(0)
        return self.maps[key]


class LaneRuntime:
    """Same call as :class:`efficientfuser.deploy.runtime.OnnxModel`, on a lanes folder."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        meta_file = self.folder / LANES_META
        if not meta_file.exists():
            raise FileNotFoundError(f"{meta_file}: not a lanes folder (export it with --lanes)")
        meta = read_yaml(meta_file)
        self.config: Config = config_from_dict(meta[CONFIG_METADATA_KEY])
        # the fingerprints of the export (deploy/fingerprint.py); every graph carries the same
        self.metadata: dict[str, str] = {k: str(meta[k]) for k in (WEIGHTS_KEY, NETWORK_KEY) if k in meta}

        def session(name: str, **options):
            made = cpu_session(self.folder / name, **options)
            own = made.get_modelmeta().custom_metadata_map
            if {k: own[k] for k in (WEIGHTS_KEY, NETWORK_KEY) if k in own} != self.metadata:
                raise GraphError(f"{self.folder / name}: not from the same export as {meta_file}")
            return made

        self.lanes = {v: [session(f"{v}_{i}.onnx", threads=1) for i in range(STAGES)] for v in VIEWS}
        self.embed_halves = (
            (session("main_embed_top.onnx", threads=1), session("main_embed_bottom.onnx", threads=1))
            if meta.get("split_main_embed", False)
            else None
        )
        self.head = session("head.onnx", spin=True)  # both cores
        self.pool = ThreadPoolExecutor(max_workers=1)  # the focus lane; main runs in the caller

    def _focus_lane(self, feeds: dict[str, np.ndarray], hand: _Handover) -> None:
        """The focus core's part of a call: the bottom half of the main embedding (if split),
        then the focus view's stages, each after the main view's previous one."""
        try:
            if self.embed_halves is not None:
                hand.put("main_bottom", self.embed_halves[1].run(None, {"main": feeds["main"]})[0])
            lf = self.lanes["focus"]
            f = lf[0].run(None, {"focus": feeds["focus"]})[0]
            hand.put(("focus", 0), f)
            for i in range(1, STAGES):
                f = lf[i].run(None, {"own": f, "other": hand.get(("main", i - 1))})[0]
                hand.put(("focus", i), f)
        except BaseException as exc:  # the main lane must not wait for ever
            hand.error = exc
            raise

    def __call__(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        feeds = {k: np.asarray(inputs[k], dtype=np.float32) for k in INPUT_NAMES}
        if feeds["main"].shape[0] != 1:
            raise ValueError(f"main: the lane runtime takes batch 1, got shape {feeds['main'].shape}")
        hand = _Handover()
        job = self.pool.submit(self._focus_lane, feeds, hand)
        lm = self.lanes["main"]
        if self.embed_halves is None:
            m = lm[0].run(None, {"main": feeds["main"]})[0]
        else:
            m_top = self.embed_halves[0].run(None, {"main": feeds["main"]})[0]
            m = lm[0].run(None, {"embedded": np.concatenate([m_top, hand.get("main_bottom")], axis=2)})[0]
        hand.put(("main", 0), m)
        for i in range(1, STAGES):
            m = lm[i].run(None, {"own": m, "other": hand.get(("focus", i - 1))})[0]
            hand.put(("main", i), m)
        f = hand.get(("focus", STAGES - 1))
        job.result()
        outs = self.head.run(
            None,
            {
                "m": m,
                "f": f,
                "speed": feeds["speed"],
                "target_point": feeds["target_point"],
                "command": feeds["command"],
            },
        )
        return dict(zip(OUTPUT_NAMES, outs))


__all__ = ["STAGES", "VIEWS", "LANES_META", "LaneRuntime"]
