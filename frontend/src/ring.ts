/**
 * A fixed-capacity ring buffer of sample columns in Float64Arrays.
 *
 * Appending never allocates; the oldest samples are overwritten once the buffer is full.
 * Samples are addressed by their logical index 0..length-1 (0 = oldest).
 */
export class ColumnRing<C extends string> {
  readonly capacity: number;
  readonly columns: readonly C[];
  private readonly bufs: Record<C, Float64Array>;
  private head = 0; // physical index of the oldest sample
  private len = 0;

  constructor(columns: readonly C[], capacity: number) {
    if (!Number.isInteger(capacity) || capacity < 1) throw new RangeError(`capacity must be a positive integer, got ${capacity}`);
    this.capacity = capacity;
    this.columns = columns;
    this.bufs = {} as Record<C, Float64Array>;
    for (const c of columns) this.bufs[c] = new Float64Array(capacity);
  }

  get length(): number {
    return this.len;
  }

  clear(): void {
    this.head = 0;
    this.len = 0;
  }

  /** Append n samples taken from `batch[c][from .. from+n)` for every column. */
  append(batch: Readonly<Record<C, ArrayLike<number>>>, n: number, from = 0): void {
    if (n <= 0) return;
    // Only the last `capacity` samples of a huge batch can survive.
    if (n > this.capacity) {
      from += n - this.capacity;
      n = this.capacity;
    }
    const cap = this.capacity;
    const tail = (this.head + this.len) % cap;
    for (const c of this.columns) {
      const src = batch[c];
      const dst = this.bufs[c];
      let w = tail;
      for (let i = 0; i < n; i++) {
        dst[w] = src[from + i] as number;
        w = w + 1 === cap ? 0 : w + 1;
      }
    }
    const overflow = this.len + n - cap;
    if (overflow > 0) {
      this.head = (this.head + overflow) % cap;
      this.len = cap;
    } else {
      this.len += n;
    }
  }

  /** Value of column c at logical index i (0 = oldest). */
  at(c: C, i: number): number {
    return this.bufs[c][(this.head + i) % this.capacity] as number;
  }

  /** The newest value of column c, or NaN when empty. */
  last(c: C): number {
    return this.len === 0 ? Number.NaN : this.at(c, this.len - 1);
  }

  /**
   * First logical index whose value in the (non-decreasing) column c is >= x;
   * `length` when none is.
   */
  lowerBound(c: C, x: number): number {
    let lo = 0;
    let hi = this.len;
    while (lo < hi) {
      const mid = (lo + hi) >>> 1;
      if (this.at(c, mid) < x) lo = mid + 1;
      else hi = mid;
    }
    return lo;
  }

  /**
   * Copy logical samples [start, end) of column c into out, keeping every `stride`-th one;
   * returns how many were written. Used to hand a decimated window to the charts.
   */
  copyStrided(c: C, start: number, end: number, stride: number, out: Float64Array): number {
    const buf = this.bufs[c];
    const cap = this.capacity;
    let n = 0;
    let p = (this.head + start) % cap;
    for (let i = start; i < end && n < out.length; i += stride) {
      out[n++] = buf[p] as number;
      p += stride;
      if (p >= cap) p -= cap * Math.floor(p / cap);
    }
    return n;
  }

  /** Call f(value) for the logical samples [start, end) of column c (oldest first). */
  forEach(c: C, start: number, end: number, f: (v: number) => void): void {
    const buf = this.bufs[c];
    const cap = this.capacity;
    let p = (this.head + start) % cap;
    for (let i = start; i < end; i++) {
      f(buf[p] as number);
      p = p + 1 === cap ? 0 : p + 1;
    }
  }
}
