"""Prints one line from `eigenlight eval --json` on stdin: the first row's
label, P, bytes per pixel and held-out 8-bit PSNR. Arguments: extra labels."""
import json
import sys

row = json.load(sys.stdin)["rows"][0]
labels = " ".join(f"{a:<7}" for a in sys.argv[1:])
print(
    f"{row['variant']:<11} {labels} P={row['components']:<3} "
    f"{row['bytes_per_pixel']:5.1f} B/px  {row['holdout']['psnr_8bit_db']:.2f}"
)
