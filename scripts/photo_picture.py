"""One labelled row, input | albedo | normals | relit, of a photograph run through the shipped model
(results/photo_astronaut.png; the commands are in docs/results.md):

    python scripts/photo_picture.py PHOTO.png DECOMPOSED_DIR RELIT_DIR OUT.png
"""
import sys
import cv2
import numpy as np
import diffren
from diffren.runtime.encodings import srgb_encode
from diffren.runtime.outputs.preview import to_display

photo, dec, relit, out = sys.argv[1:5]
T = 224
inp = cv2.cvtColor(cv2.imread(photo), cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
b = diffren.read_clip(dec).buffers
r = diffren.read_clip(relit).buffers["rgb"][0]
tiles = [("input photograph", inp),
         ("albedo (estimated)", to_display("albedo", b["albedo"])[0]),
         ("normals (estimated)", to_display("normal", b["normal"])[0]),
         ("relit: studio.exr", srgb_encode(np.clip(r, 0.0, 1.0)))]
row = []
for label, img in tiles:
    t = cv2.resize(np.ascontiguousarray(img), (T, T), interpolation=cv2.INTER_AREA)
    t = (np.clip(t, 0, 1) * 255 + 0.5).astype(np.uint8)
    head = np.full((22, T, 3), 255, np.uint8)
    cv2.putText(head, label, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    row.append(np.concatenate([head, t], axis=0))
    row.append(np.full((T + 22, 4, 3), 255, np.uint8))
sheet = np.concatenate(row[:-1], axis=1)
cv2.imwrite(out, cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9])
print(out, sheet.shape)
