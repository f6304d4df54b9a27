"""Extract fCal's segmented dots of a recording from its results XML into a CSV.

    python tests/data/plus/segmented.py RESULTS.xml OUT.csv [CalibrationData|ValidationData]
"""
import sys

from usvs.pipeline.bench.real import read_plus_segmentation, write_segmented_csv

if __name__ == "__main__":
    write_segmented_csv(read_plus_segmentation(sys.argv[1], *sys.argv[3:4]), sys.argv[2])
