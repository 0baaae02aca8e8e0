"""nowwam: a TorchRL-native reference implementation of the NowWAM robot policy."""
__version__ = "0.1.0.dev0"
