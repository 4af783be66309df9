_target_: sn.data.meshmnist.MeshMNISTDataModule
# A folder of MNIST-format IDX files (train-images-idx3-ubyte[.gz], train-labels-idx1-ubyte[.gz],
# t10k-...). The default is Debian's dataset-fashion-mnist (`make install` installs it): that is
# Fashion-MNIST in MNIST's format, not the digits. For the paper's MeshMNIST point this at MNIST.
images: /usr/share/datasets/fashion-mnist
train_images: null         # null: the whole file (60k); the presets use the first N
test_images: null          # null: the whole file (10k)
val_fraction: 0.05
height: 1.0                # z = height · grey value in [0, 1], on the 27 x 27 pixel square (the paper
                           # does not say; at 1 the steepest slopes stay near 45 degrees)
triangulation:             # sn.geometry.heightfield.TriangulationParams
  side: 27.0               # the square [0, side]² of the pixel centres: 28 x 28 images
  radius: 1.0              # Poisson-disk radius (Sec. 6.1: about 500 points; Fig. 3 also shows 1.5)
  candidates: 30           # Bridson's tries around each active point
  min_quality: 0.2         # redraw a triangulation with a triangle below this (1: equilateral),
                           # flat when drawn and lifted when paired with an image
  max_tries: 20
train_triangulations: 10000  # the banks of flat Poisson-disk triangulations that images are paired with
test_triangulations: 2000
# true: a training image meets a fresh triangulation from the bank each time it is drawn, the
# paper's sampling process over meshes, so the models learn shapes rather than one mesh per
# digit; false: one fixed triangulation per image. Validation and test are always fixed.
resample: true
batch_size: 32
num_workers: 2
generation_workers: null   # null: all cores
cache_dir: null            # null: $XDG_CACHE_HOME/sn, else ~/.cache/sn (one cache for every folder you run from)
seed: 0                    # the dataset is a fixed benchmark: the run's `seed` varies training only
verify_cache: true
