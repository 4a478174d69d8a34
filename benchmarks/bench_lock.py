"""The object-storage writer lock under races, on the local S3 server (moto's server mode on 127.0.0.1).

1. ``--pairs`` pairs of writer processes, each pair on its own store, all calling ``writer_lock`` at the same
   moment (after their imports and S3 client set-up): how many pairs had exactly one writer, the lock kind,
   and how far apart the two writers of a pair started.
2. The server itself: ``--puts`` rounds of two threads sending a create-only PUT (``If-None-Match: *``) of one
   key at the same moment: how often both succeeded (a server that checks the condition and writes in two
   steps lets both through now and then; lidpm reads its lease back after the PUT for that reason).

    python benchmarks/bench_lock.py [--pairs 10] [--puts 200]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
from pathlib import Path

HERE = Path(__file__).resolve()
sys.path.insert(0, str(HERE.parents[1]))
sys.path.insert(0, str(HERE.parents[1] / "tests"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=10)
    ap.add_argument("--puts", type=int, default=200)
    args = ap.parse_args()
    from _s3tools import moto_server, race_writers, s3_env

    os.environ.update(s3_env())
    with tempfile.TemporaryDirectory() as tmp, moto_server(Path(tmp)) as endpoint:
        import s3fs

        fss = [s3fs.S3FileSystem(endpoint_url=endpoint, skip_instance_cache=True) for _ in range(2)]
        fss[0].mkdir("bench")
        urls = [f"s3://bench/race{k}.zarr" for k in range(args.pairs)]
        results = []
        for k in range(0, len(urls), 5):  # five pairs (ten processes) at a time on the 2-core machine
            results += race_writers(endpoint, urls[k:k + 5])
        one, spreads, kinds = 0, [], set()
        for pair in results:
            words = sorted(t.split()[0] for t in pair if t)
            if words == ["got", "refused"]:
                one += 1
                got, refused = sorted(pair)
                kinds.add(got.split()[1])
                spreads.append(abs(float(got.split()[2]) - float(refused.split()[1])))
        print(f"lock: {one} of {len(results)} racing pairs had exactly one writer (kind {', '.join(sorted(kinds))});"
              f" the two writers of a pair started {1000 * min(spreads):.1f} to {1000 * max(spreads):.1f} ms "
              "apart", flush=True)

        for f in fss:
            f.ls("bench")
        both = 0
        for k in range(args.puts):
            ok = [False, False]
            barrier = threading.Barrier(2)

            def put(j: int, k: int = k, ok: list = ok, barrier: threading.Barrier = barrier) -> None:
                barrier.wait()
                try:
                    fss[j].call_s3("put_object", Bucket="bench", Key=f"k{k}", Body=b"w%d" % j, IfNoneMatch="*")
                    ok[j] = True
                except OSError:
                    pass

            threads = [threading.Thread(target=put, args=(j,)) for j in range(2)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            both += all(ok)
        print(f"server: both of two simultaneous create-only PUTs succeeded in {both} of {args.puts} rounds",
              flush=True)


if __name__ == "__main__":
    main()
