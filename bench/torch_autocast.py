"""The PyTorch original's train step in bf16 autocast: the anchor harness
(../shared/anchors/str_torch_bench.py, same arguments, same output and JSON line) with its model's
forward under `torch.autocast("cpu", dtype=torch.bfloat16)` (matmuls and convolutions in bf16 on
oneDNN, parameters, gradients and AdamW in float32), the counterpart of our `model.dtype=bfloat16`
rows in bench/train_bench.py. Run it with the anchor's interpreter:

    .venv-torch-anchor/bin/python bench/torch_autocast.py --size ladder-s --batch 8 --steps 10
"""

import importlib.util
from pathlib import Path

import torch

ANCHOR = Path(__file__).resolve().parents[2] / "shared" / "anchors" / "str_torch_bench.py"


def main() -> None:
    spec = importlib.util.spec_from_file_location("str_torch_bench", ANCHOR)
    anchor = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(anchor)
    forward = anchor.STRCKS.forward

    def autocast_forward(self, *args, **kwargs):
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return forward(self, *args, **kwargs)

    anchor.STRCKS.forward = autocast_forward
    anchor.main()


if __name__ == "__main__":
    main()
