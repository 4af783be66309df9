"""The names under which every task logs its curves. TensorBoard sorts its sections by name, so
the ones a user opens it for share the first section, `loss`: the training loss, and the task's
test metric (results.json's `metric`) on the validation and the test sets."""

TRAINING_LOSS = "loss/train"
VALIDATION_MEAN = "loss/validation"
# The median per sample, which one sample that blows up cannot carry as it can the mean
# (docs/temporal-diagnosis.md): what plateau schedules and sn.report's "Still improving?" read.
VALIDATION_MEDIAN = "loss/validation_median"
# The test mean, also the metric of TensorBoard's HPARAMS tab.
TEST_MEAN = "loss/test"
