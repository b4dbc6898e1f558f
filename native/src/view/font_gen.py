# Converts misc-fixed 6x13 (public domain, X11 misc fonts) to a Rust table: ASCII 32..126, 13 rows of 6 bits.
import gzip, struct, sys
d = gzip.open(sys.argv[1]).read()
assert d[:4] == b'\x01fcp'
n = struct.unpack('<i', d[4:8])[0]
tables = {}
for i in range(n):
    t, f, s, o = struct.unpack('<4i', d[8+16*i:24+16*i]); tables[t] = (f, o)
def rd(t):
    f, o = tables[t]
    fmt = struct.unpack('<i', d[o:o+4])[0]
    e = '>' if fmt & 4 else '<'
    return fmt, e, o + 4
fmt, e, o = rd(4)
if fmt & 0x100:
    cnt = struct.unpack(e+'h', d[o:o+2])[0]; o += 2
    mets = [tuple(b - 0x80 for b in d[o+5*i:o+5*i+5]) for i in range(cnt)]
else:
    cnt = struct.unpack(e+'i', d[o:o+4])[0]; o += 4
    mets = [struct.unpack(e+'6h', d[o+12*i:o+12*i+12])[:5] for i in range(cnt)]
bfmt, be, o = rd(8)
gc = struct.unpack(be+'i', d[o:o+4])[0]; o += 4
offs = struct.unpack(be+'%di' % gc, d[o:o+4*gc]); o += 4*gc
sizes = struct.unpack(be+'4i', d[o:o+16]); o += 16
bits = d[o:o+sizes[bfmt & 3]]
pad = 1 << (bfmt & 3); msbit = bool(bfmt & 8)
efmt, ee, o = rd(32)
min2, max2, minb1, maxb1, dflt = struct.unpack(ee+'5h', d[o:o+10]); o += 10
idx = struct.unpack(ee+'%dh' % ((max2-min2+1)*(maxb1-minb1+1)), d[o:o+2*(max2-min2+1)*(maxb1-minb1+1)])
W, H, ASC = 6, 13, 11
out = []
for c in range(32, 127):
    g = idx[c - min2]
    lsb, rsb, width, asc, desc = mets[g]
    w = rsb - lsb; h = asc + desc
    stride = ((w + 7) // 8 + pad - 1) // pad * pad
    rows = [0] * H
    for y in range(h):
        for x in range(w):
            byte = bits[offs[g] + y * stride + x // 8]
            on = (byte >> (7 - x % 8)) & 1 if msbit else (byte >> (x % 8)) & 1
            cy, cx = ASC - asc + y, lsb + x
            if on and 0 <= cy < H and 0 <= cx < W:
                rows[cy] |= 1 << (W - 1 - cx)
    out.append(rows)
print('//! The misc-fixed 6x13 bitmap font (public domain, from the X11 misc fonts), ASCII 32..=126: 13 rows')
print('//! of 6 pixels per glyph, bit 5 the leftmost column. Generated from 6x13.pcf.gz.')
print()
print('pub const W: usize = 6;')
print()
print('#[rustfmt::skip]')
print('pub const GLYPHS: [[u8; 13]; 95] = [')
for c, rows in zip(range(32, 127), out):
    print('    [' + ', '.join('0x%02x' % r for r in rows) + '], // %r' % chr(c))
print('];')
# preview
for c in 'Ag':
    for r in out[ord(c) - 32]:
        sys.stderr.write(''.join('#' if r >> (5 - i) & 1 else '.' for i in range(6)) + '\n')
