"""Training and prediction throughput of the Scene Informer on one GPU: batch 20, mixed precision.

``benchmarks/gpu.sh`` sets up the environment and runs this; it works from ``train.py``'s
functions and samples (the demo's generated traffic, occ. inf., made once under
``OCCSIM_BENCH_DIR``). For the model of ``--config`` (the paper's, ``default``), in float16
compute with loss scaling, it prints:

- the traced training step (``make_train_step``, the step ``train`` runs) on batches held in
  memory: its first call (tracing and optimising the graph), and samples/s, the fastest of
  ``--rounds`` turns of ``--steps`` steps; this is what the device sustains;
- ``train`` end to end from Parquet for ``--train-steps`` steps (input pipeline, logging,
  checkpoint; its first step untimed): what ``occsim train`` gets;
- ``predict`` of the trained model over ``--predict`` examples (its first batch untimed);

each with the peak device memory it took (TensorFlow's allocator, which grows as needed), or
with ``--cpu``, the peak RSS: a smoke check on a machine without a GPU.

    python benchmarks/gpu.py [--cpu] [--config default] [--batch-size 20] [--scenarios 100]
                             [--steps 20] [--rounds 3] [--train-steps 60] [--predict 400]
"""

from __future__ import annotations

import argparse
import itertools
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from train import held_batches, make_samples, predict_samples_per_second, steps_per_second, train_from_parquet  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cpu", action="store_true", help="run on the CPU, a smoke check where there is no GPU")
    parser.add_argument("--config", default="default", help="named model config (occsim.model.config)")
    parser.add_argument("--batch-size", type=int, default=20)
    parser.add_argument("--scenarios", type=int, default=100, help="generated scenarios the samples come from")
    parser.add_argument("--steps", type=int, default=20, help="training steps per turn")
    parser.add_argument("--rounds", type=int, default=3, help="turns of the training step; the fastest counts")
    parser.add_argument("--train-steps", type=int, default=60, help="steps of train() end to end, the first untimed")
    parser.add_argument("--predict", type=int, default=400, help="examples predicted, the first batch untimed")
    args = parser.parse_args()
    began = time.perf_counter()
    if args.cpu:
        os.environ["CUDA_VISIBLE_DEVICES"] = ""  # before TensorFlow loads: it then sees no GPU
    # Allocate device memory as it is needed rather than all of it at start, so that the
    # allocator's peak is what the work took.
    os.environ.setdefault("TF_FORCE_GPU_ALLOW_GROWTH", "true")

    from occsim.model import backend

    tf = backend.load()
    import keras

    from occsim.datasets.samples import read_samples
    from occsim.model.config import ModelConfig, TrainConfig
    from occsim.model.network import build_model
    from occsim.model.training import make_optimizer, make_train_step

    gpus = tf.config.list_physical_devices("GPU")
    if not args.cpu and not gpus:
        print(
            "TensorFlow sees no GPU: check `nvidia-smi`, and that the environment holds TensorFlow's CUDA "
            "wheels (`pip install -e '.[gpu]'`, as gpu.sh does); pass --cpu for a smoke check without one",
            file=sys.stderr,
        )
        return 1
    device = "CPU:0" if args.cpu else "GPU:0"
    if args.cpu:
        name = "CPU (smoke check)"
    else:
        name = tf.config.experimental.get_device_details(gpus[0]).get("device_name", "GPU")

    def memory_reset() -> None:
        if not args.cpu:
            tf.config.experimental.reset_memory_stats(device)

    def memory_peak() -> str:
        if args.cpu:
            return f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2:.2f} GiB"
        return f"peak GPU memory {tf.config.experimental.get_memory_info(device)['peak'] / 1024**3:.2f} GiB"

    print(f"device: {name}; TensorFlow {tf.__version__}, Keras {keras.__version__}", flush=True)
    samples = make_samples(args.scenarios)
    dataset = read_samples(samples)
    examples = [sample.to_example() for sample in dataset]
    anchors = [len(example["anchors"]) for example in examples]
    config = ModelConfig.named(args.config)
    train_config = TrainConfig(batch_size=args.batch_size, grad_accumulation=1, mixed_precision=True)
    print(
        f"{len(examples)} samples of {args.scenarios} generated scenarios (occ. inf.), anchors {min(anchors)}.."
        f"{max(anchors)} (mean {np.mean(anchors):.0f}); config {args.config}, batch {args.batch_size}, "
        f"mixed precision; ready after {time.perf_counter() - began:.0f} s",
        flush=True,
    )

    with tf.device(device):
        spec, batches = held_batches(examples, config, args.batch_size)
        keras.utils.set_random_seed(0)
        memory_reset()
        model = build_model(config, mixed_precision=True)
        optimizer = make_optimizer(train_config)
        optimizer.build(model.trainable_variables)
        step = make_train_step(model, optimizer, train_config, spec)
        start = time.perf_counter()
        float(step(batches[0])["total"])
        first = time.perf_counter() - start
        rates = [steps_per_second(step, batches, args.steps) * args.batch_size for _ in range(args.rounds)]
        parameters = int(sum(np.prod(v.shape) for v in model.trainable_variables))
        print(
            f"train step  {max(rates):8.1f} samples/s  (fastest of {args.rounds} turns of {args.steps} steps, "
            f"spread {max(rates) / min(rates):.2f}; first call {first:.1f} s; {parameters:,} parameters); "
            f"{memory_peak()}",
            flush=True,
        )
        del model, optimizer, step

        memory_reset()
        result = train_from_parquet(dataset, config, train_config, args.train_steps)
        print(
            f"train()     {result.samples_per_second:8.1f} samples/s  (end to end from Parquet, "
            f"{args.train_steps} steps, the first untimed); {memory_peak()}",
            flush=True,
        )

        memory_reset()
        predicted = list(itertools.islice(itertools.cycle(examples), args.predict))
        rate = predict_samples_per_second(result.model, predicted, args.batch_size)
        print(f"predict     {rate:8.1f} samples/s  ({args.predict} examples, the first batch untimed); {memory_peak()}")
    print(f"measured in {time.perf_counter() - began:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
