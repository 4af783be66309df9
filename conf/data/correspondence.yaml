_target_: sn.data.correspondence.CorrespondenceDataModule
# Default data: subjects of real CGAL meshes (Debian's libcgal-demo), each the source under its own
# smooth non-isometric deformation, in ARAP poses, every pose remeshed on its own so that no two
# shapes share connectivity. Pairs are within one shape family, within and across subjects.
shapes: [man, armadillo, homer, camel, elephant, bear]
subjects: 10               # per shape family (MPI-FAUST: 10 subjects)
poses: 10                  # per subject (MPI-FAUST: 10 poses)
# The split. subjects (the paper's FAUST protocol): the last test_subjects subjects of every family
# are test, bodies never seen in training. poses: the last test_poses poses of every subject (new
# poses of trained bodies). shapes: every shape of the families test_shapes.
holdout: subjects
test_subjects: 2
test_poses: 2
test_shapes: []
subject:                   # sn.geometry.subjects.SubjectParams: how a subject differs from its source
  scale_spread: 0.2        # std of the log per-axis scales (their product is 1)
  bulges: 8                # smooth bulges and thinnings along the normals
  bulge_radius: 0.1        # their Gaussian radius (unit bounding-box diagonal)
  bulge_amplitude: 0.008   # their largest normal displacement
pose:                      # sn.geometry.correspondence.PoseParams
  handles: 6               # extremities by farthest-point sampling; the first stays fixed
  handle_fraction: 0.03    # of the vertices, nearest to each extremity, moved rigidly
  max_angle: 60.0          # degrees of each handle's rotation about the centroid (docs/results/correspondence.md)
  iterations: 30           # ARAP local-global steps
# Rigid motions (none, vertical: about up_axis, so3). augment turns each training shape anew at every
# draw; test_rotation turns each test shape once, seeded by data.seed. The paper's: none and none.
augment:
  rotation: none
test_rotation: none
up_axis: y                 # MPI-FAUST's. The CGAL meshes stand along different axes (the man along z), so on
                           # them `vertical` turns about one fixed world axis, not each body's up
# MPI-FAUST instead: the folder holding training/registrations/tr_reg_000.ply ... tr_reg_099.ply
# (scan 10 s + p is subject s in pose p). With holdout=subjects the first faust_train scans train
# (a multiple of 10, so that no subject is split; the paper's 80 / 20: subjects 8 and 9 are test). With remesh false the registrations keep the
# template's connectivity and the ground truth is the identity.
faust: null
faust_train: 80
# A remeshed benchmark instead (FAUST_r, SCAPE_r as GeomFmaps, DiffusionNet and their successors
# use them): the folder holding shapes/<name>.off and correspondences/<name>.vts (line i: the
# 1-based vertex at reference point i). Shapes are taken in sorted name order, the first
# remeshed_train for training (FAUST_r: 80 of 100; SCAPE_r: 51 of 71), each as given (no remeshing:
# `vertices` and `remesh` are not read), centred on its area-weighted centroid and scaled to unit
# total area, as those projects normalise them. Only vertices at reference points are labelled:
# the loss ignores the others, and the metric averages over every reference point, as the
# published errors do. Test on another benchmark with
#   python -m sn.evaluate RUN data.remeshed=SCAPE_r data.remeshed_train=51
remeshed: null
remeshed_train: 80
vertices: 2000             # remeshed shapes have about this many vertices (FAUST: 6,890 unremeshed)
remesh: true               # the paper remeshed FAUST, removing the common-connectivity bias
# A source vertex is labelled with the target vertex nearest to its true point, when that is
# within this many target mean edge lengths (the paper kept the 60-70 % of FAUST matches within
# a small distance; results.json records the fraction kept).
label_tolerance: 0.5
source_folder: null        # a folder of your own meshes (named in `shapes`) instead of CGAL's
source_edge_length: 0.01   # the sources are normalised and remeshed at this edge length first
val_fraction: 0.05         # of the training pairs
batch_size: 4              # pairs
num_workers: 2
generation_workers: null   # null: all cores
cache_dir: null            # null: $XDG_CACHE_HOME/sn, else ~/.cache/sn (one cache for every folder you run from)
seed: 0                    # the dataset is a fixed benchmark: the run's `seed` varies training only
verify_cache: true
