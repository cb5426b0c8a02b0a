"""Compare global-teacher designs quickly (cut layer, pooling, clusters, PCA/whitening).

Not part of the build: it records how the shipped configuration was chosen. Clusters and PCA are
fitted on a training-pool subset only; the evaluation scenes are only scored.

    ../../.venv/bin/python -W ignore -m teachers.explore_global --images 800   # from tools/model
"""

from __future__ import annotations

import argparse
import json
import sys

import torch
from torch import nn

from . import evaluate, global_teacher, onnx_tools
from .common import CACHE_DIR, OUTPUT_DIR, load_gray, trainpool_images

LAYERS = (13, 16, 17, 18)


class MultiCut(nn.Module):
    """The backbone up to the deepest layer, returning the map after each layer in LAYERS."""

    def __init__(self) -> None:
        super().__init__()
        self.backbone = global_teacher.Backbone(max(LAYERS))

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, ...]:
        rgb = torch.cat([image, image, image], dim=1)
        x = (rgb - self.backbone.mean) * self.backbone.inv_std
        outputs = []
        for index, block in enumerate(self.backbone.features):
            x = block(x)
            if index in LAYERS:
                outputs.append(x)
        return tuple(outputs)


def maps_for(session, paths, height, width, flip=False) -> dict[int, list[torch.Tensor]]:
    result: dict[int, list[torch.Tensor]] = {layer: [] for layer in LAYERS}
    for path in paths:
        image = load_gray(path, height, width)[None, None]
        if flip:
            image = image[..., ::-1].copy()
        for layer, fmap in zip(LAYERS, session.run(None, {"image": image})):
            result[layer].append(torch.from_numpy(fmap).half())
    return result


def pool_all(pooling: nn.Module, maps: list[torch.Tensor]) -> torch.Tensor:
    with torch.no_grad():
        return torch.cat([pooling(m.float()) for m in maps])


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=1200, help="trainpool images to fit on")
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--layers", type=int, nargs="+", default=list(LAYERS), help="cut layers to score")
    parser.add_argument("--clusters", type=int, nargs="*", default=[16, 32, 64])
    parser.add_argument("--no-gem", action="store_true")
    args = parser.parse_args(argv)
    torch.manual_seed(0)
    path = CACHE_DIR / f"explore-multicut-{args.height}x{args.width}.onnx"
    path.parent.mkdir(parents=True, exist_ok=True)
    with torch.no_grad():
        torch.onnx.export(MultiCut().eval(), (torch.rand(1, 1, args.height, args.width),), str(path),
                          input_names=["image"], opset_version=13)
    session = onnx_tools.session(path, 2)
    data = evaluate.retrieval_set()
    query_maps = maps_for(session, [v.path for v in data.queries], args.height, args.width)
    reference_maps = maps_for(session, [v.path for v in data.references], args.height, args.width)
    groups = evaluate.validation_groups()
    proxy_paths = [p for members in groups.values() for p in members]
    proxy_maps = maps_for(session, proxy_paths, args.height, args.width)
    held_out = set(proxy_paths)
    pool = global_teacher._subset([p for p in trainpool_images() if p not in held_out], args.images, 0)
    print(f"trainpool subset: {len(pool)} images (+ mirrors)", flush=True)
    train_maps = maps_for(session, pool, args.height, args.width)
    mirror_maps = maps_for(session, pool, args.height, args.width, flip=True)

    rows = []

    def score(label: str, pooling: nn.Module, layer: int, projections: dict) -> None:
        q = pool_all(pooling, query_maps[layer])
        r = pool_all(pooling, reference_maps[layer])
        v = pool_all(pooling, proxy_maps[layer])
        variants = {"raw": (q, r, v)}
        if projections:
            train = torch.cat([pool_all(pooling, train_maps[layer]), pool_all(pooling, mirror_maps[layer])])
            for name, (dims, whitening) in projections.items():
                if dims > min(train.shape[0] - 1, train.shape[1]):
                    continue
                projection = global_teacher.fit_projection(train, dims, whitening)
                with torch.no_grad():
                    variants[name] = (projection(q), projection(r), projection(v))
        for name, (qd, rd, vd) in variants.items():
            metrics = evaluate.retrieval_metrics(data, qd.numpy(), rd.numpy())
            row = {"config": f"{label} {name}", "dims": int(qd.shape[1])}
            row.update({k: round(v, 3) for k, v in metrics.items() if "@" in k or "mAP" in k})
            proxy = evaluate.validation_metrics(dict(zip(proxy_paths, vd.numpy())), groups)
            row.update({k: round(v, 3) for k, v in proxy.items() if "@" in k})
            rows.append(row)
            print(json.dumps(row), flush=True)

    projections = {
        "pca1024": (1024, "none"), "white1024": (1024, "pca"), "shrunk1024": (1024, "shrunk"),
        "shrunk512": (512, "shrunk"), "shrunk2048": (2048, "shrunk"),
    }
    for layer in args.layers:
        gem = global_teacher.GeM()
        if not args.no_gem:
            score(f"L{layer} GeM", gem, layer, {"white": (min(global_teacher.FEATURE_CHANNELS[layer], 512), "pca"),
                                                 "shrunk": (min(global_teacher.FEATURE_CHANNELS[layer], 512), "shrunk")})
        locals_ = torch.cat([
            global_teacher.l2_normalise(m.float(), dim=1).flatten(2)[0].T[torch.randperm(m.shape[2] * m.shape[3])[:64]]
            for m in train_maps[layer]
        ])
        for clusters in args.clusters:
            centres = global_teacher.kmeans(locals_, clusters, 0)
            alpha = global_teacher.assignment_sharpness(locals_, centres)
            vlad = global_teacher.NetVLAD(centres, alpha)
            dims = clusters * global_teacher.FEATURE_CHANNELS[layer]
            score(f"L{layer} NetVLAD K{clusters}", vlad, layer, projections if dims <= 20480 else {})
    out = OUTPUT_DIR / f"explore-global-{args.height}x{args.width}-L{'-'.join(map(str, args.layers))}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rows, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
