"""fltp-flower: federated trajectory prediction with active client selection, on Flower."""

__version__ = "0.1.0"
