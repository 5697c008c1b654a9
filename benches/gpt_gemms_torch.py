"""The matrix products of one GPT train step of torch_nn.py (the shapes of learner/benches/gpt_gemms.rs), each timed alone with torch.mm, one thread."""
import torch, time
torch.set_num_threads(1)
n=2048; sh=[]
for _ in range(2):
    for o,i in [(384,128),(128,128),(512,128),(128,512)]:
        sh += [(o,i,n,1),(o,n,i,1),(i,o,n,1)]
    sh.append((32,32,32,256*6))
sh += [(64,128,n,1),(64,n,128,1),(128,64,n,1)]
tot=0; dense=0
for m,k,nn,c in sh:
    a=torch.randn(m,k); b=torch.randn(k,nn); out=torch.empty(m,nn)
    reps=min(max(3000//c,3),20); best=1e9
    for _ in range(5):
        s=time.perf_counter()
        for _ in range(reps*c): torch.mm(a,b,out=out)
        best=min(best,(time.perf_counter()-s)/reps)
    tot+=best
    if c == 1: dense+=best
print(f"torch: the GEMMs of one GPT step take {tot*1e3:.1f} ms ({dense*1e3:.1f} ms without the per-head attention products)")
