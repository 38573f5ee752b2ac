"""ddn_rl: procedure planning in instructional videos with Dual Dynamics Networks, on TorchRL.

Importing the top-level package is cheap: it imports neither torch nor torchrl. Import the
sub-packages you need (``ddn_rl.data``, ``ddn_rl.modules``, ``ddn_rl.planners`` ...).

``import ddn_rl`` registers the ``crosstask`` dataset with TorchRL, lazily (:mod:`ddn_rl._registration`)::

    import ddn_rl
    from torchrl.data.datasets import load_dataset
    train = load_dataset("crosstask:train", horizon=3)   # a ddn_rl.data.CrossTaskPlanning

Examples:
    >>> import ddn_rl
    >>> ddn_rl.__version__, ddn_rl._registration.DATASET_FACTORY
    ('0.1.0', 'ddn_rl.data.dataset:CrossTaskPlanning')
"""

__version__ = "0.1.0"

from ddn_rl import _registration

_registration.install()
