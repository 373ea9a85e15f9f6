# Settings shared by every dataset (each data/*.yaml starts from these)
_target_: reloc.data.datamodule.RelocDataModule
source: rendered      # rendered|7scenes|tum|posenet
root: null            # the dataset folder (rendered: the benchmark cache folder)
test_root: null       # a separate folder for the test split (TUM: another sequence)
val_root: null        # a separate folder for validation (default: the dataset's val or test split)
reader_kwargs: {}     # extra reader arguments (intrinsics=..., max_dt=... for TUM)
train_split: train
val_split: auto       # auto: the dataset's validation split (ValSplit.txt, val_root); else val_blocks; else the test split
# A dataset without a validation split: {size, period, gap} holds out every period-th block of size consecutive
# frames of each training sequence as the validation split, dropping gap training frames on each side of it (the
# training split loses them all); null: the validation frames are the test frames, and nothing is chosen by them
val_blocks: null
test_split: test
short_side: 112       # images are decoded and resized once to this shorter side (paper: 256)
batch_size: 24        # training batch (the CPU default; experiment=paper: 32)
eval_batch_size: 64
num_workers: 0        # DataLoader workers (the cache makes loading cheap; 0 is fastest on 2 cores)
cache: true           # decode-once memory-mapped cache (false: decode every epoch)
cache_dir: null       # null: $RELOC_CACHE/frames
seed: ${oc.select:seed,0}  # the training order of every epoch (reloc.data.datamodule.EpochSampler)
pin_memory: auto      # auto: pinned batches (copied to the GPU without blocking) when there is a CUDA GPU
