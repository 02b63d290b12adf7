# Per camera, the median over windows of each window's best mounting turn
# (XP WINDOW lines of mounting-turns-own-motion.patch), for the eval rows
# labelled ARGV[2] ("all" = Calib): python3 mounting-turns.py xp.err all
import re,statistics as st,sys
buf=[];res={}
num=r'-?\d+\.?\d*(?:e-?\d+)?'
for l in open(sys.argv[1]):
    if l.startswith('XP WINDOW'):
        m=re.match(r'XP WINDOW (\d+) camera (\d+) turn (.*)',l)
        v=re.findall(num,m.group(3)) if 'Some' in m.group(3) else None
        buf.append((int(m.group(1)),int(m.group(2)),v and (float(v[0]),float(v[1]))))
    else:
        p=l.split()
        log=p[2].split('/')[-1][:12]; label=p[3]
        if label==sys.argv[2]: res[log]=buf
        buf=[]
allx=[];ally=[]
for log,b in res.items():
    out=[]
    for c in range(5):
        vs=[v for w,cc,v in b if cc==c and v]
        n=len([1 for w,cc,v in b if cc==c])
        if vs:
            mx=st.median([v[0] for v in vs]); my=st.median([v[1] for v in vs])
            allx.append(mx); ally.append(my)
            out.append('%5.1f,%5.1f(%d/%d)'%(mx,my,len(vs),n))
        else: out.append('   None(0/%d)   '%n)
    print(log, ' '.join(out))
print('abs median x', st.median([abs(v) for v in allx]), 'y', st.median([abs(v) for v in ally]), 'n', len(allx))
