"""PyTorch's GPT train step alone (batch 64 x context 32, one thread): the GPT, optimiser and
loss of ../shared/peers/torch_nn.py, unchanged, for the short paired runs of
benches/gpt_vs_torch.sh. Prints the median ms of 10 steps after 3 warm-up steps."""
import time
import torch, torch.nn as nn

torch.set_num_threads(1)
torch.manual_seed(0)


class GPT(nn.Module):
    def __init__(self, vocab=64, d=128, heads=4, layers=2, ctx=64):
        super().__init__()
        self.tok, self.pos = nn.Embedding(vocab, d), nn.Embedding(ctx, d)
        block = nn.TransformerEncoderLayer(d, heads, 4 * d, dropout=0.0, activation="gelu", batch_first=True, norm_first=True)
        self.blocks = nn.TransformerEncoder(block, layers)
        self.head = nn.Linear(d, vocab)
        self.register_buffer("mask", nn.Transformer.generate_square_subsequent_mask(ctx))

    def forward(self, t):
        h = self.tok(t) + self.pos.weight[: t.shape[1]]
        return self.head(self.blocks(h, mask=self.mask[: t.shape[1], : t.shape[1]], is_causal=True))


batch, ctx = 64, 32
gpt = GPT(ctx=ctx)
opt = torch.optim.AdamW(gpt.parameters(), 3e-4)
t = torch.randint(0, 64, (batch, ctx + 1))


def step():
    opt.zero_grad(set_to_none=True)
    logits = gpt(t[:, :-1])
    loss = nn.functional.cross_entropy(logits.reshape(-1, 64), t[:, 1:].reshape(-1))
    loss.backward()
    opt.step()


for _ in range(3):
    step()
ts = []
for _ in range(10):
    s = time.perf_counter()
    step()
    ts.append(time.perf_counter() - s)
ts.sort()
print(f"{ts[len(ts) // 2] * 1e3:.2f}")
