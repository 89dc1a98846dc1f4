"""Data layer: Scan records, official-layout readers, label spaces and the synthetic benchmark.

Submodules are imported lazily-by-name by users (``m3net.data.datasets``, ``m3net.data.synthetic``);
this package exposes the common names.
"""
from .labels import LabelMap, UnifiedLabelSpace, load_labelmaps
from .scan import CameraView, DataFormatError, Scan

__all__ = ["CameraView", "DataFormatError", "LabelMap", "Scan", "UnifiedLabelSpace", "load_labelmaps"]
