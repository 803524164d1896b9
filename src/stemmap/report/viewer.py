"""The report's 3D view: a decimated cloud and the fitted stem circles, drawn by a small WebGL
viewer (one vertex per point; plotly's scatter3d builds a glyph mesh per marker and needs ~10 s
for 200 000 points without a GPU).

The payload is compact: positions quantised to 16 bits per axis over the cloud's box (1.5 mm
over 100 m), the colour (height above the ground) to 8 bits, both base64; the trees as
(x, y, z at breast height, radius, id, quality) rows, from which the page draws the circles.
"""
from __future__ import annotations

import base64

import numpy as np

MAX_CLOUD_POINTS = 200_000
BREAST_HEIGHT_M = 1.3


def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a).tobytes()).decode()


def _height_above_ground(xyz: np.ndarray, trees) -> tuple[np.ndarray, str]:
    """A display-only ground when none is given: the least-squares plane through the trees'
    ground points (3 or more trees), else the lowest point."""
    g = np.array([[t.x, t.y, t.z_ground] for t in trees
                  if np.isfinite([t.x, t.y, t.z_ground]).all()], float).reshape(-1, 3)
    if len(g) >= 3:
        A = np.column_stack([np.ones(len(g)), g[:, :2]])
        c = np.linalg.lstsq(A, g[:, 2], rcond=None)[0]
        return xyz[:, 2] - (c[0] + xyz[:, :2] @ c[1:]), "height above a plane through the tree bases"
    return xyz[:, 2] - (xyz[:, 2].min() if len(xyz) else 0.0), "height above the lowest point"


def cloud_view(xyz, trees=(), hag=None, max_points: int = MAX_CLOUD_POINTS) -> dict:
    """The viewer's payload for ``xyz`` (N, 3) decimated to ``max_points`` (random, seeded) and
    the stem circles of ``trees`` (DBH circle at breast height above each tree's ground).
    ``hag``: the points' heights above the ground (colour); else from the trees' ground."""
    xyz = np.asarray(xyz, float).reshape(-1, 3)
    h = None if hag is None else np.asarray(hag, float).ravel()
    ok = np.isfinite(xyz).all(1) & (np.isfinite(h) if h is not None else True)
    idx = np.flatnonzero(ok)
    if len(idx) > max_points:
        idx = np.sort(np.random.default_rng(0).choice(idx, max_points, replace=False))
    xyz = xyz[idx]
    if h is not None and len(h) == len(ok):
        h, colour = h[idx], "height above the ground"
    else:
        h, colour = _height_above_ground(xyz, trees)
    lo = xyz.min(0) if len(xyz) else np.zeros(3)
    span = np.maximum(np.ptp(xyz, 0) if len(xyz) else np.ones(3), 1e-3)
    centre = lo + span / 2
    q = np.round((xyz - lo) / span * 65535).astype("<u2")
    h_top = max(float(np.percentile(h, 99)) if len(h) else 1.0, 1.0)
    h8 = np.round(np.clip(h / h_top, 0, 1) * 255).astype(np.uint8)
    rows = []
    for t in trees:
        if not np.isfinite([t.x, t.y, t.z_ground, t.dbh_cm]).all():
            continue
        rows.append([round(float(t.x - centre[0]), 3), round(float(t.y - centre[1]), 3),
                     round(float(t.z_ground + BREAST_HEIGHT_M - centre[2]), 3), round(float(t.dbh_cm) / 200, 4),
                     int(t.tree_id), round(float(t.quality), 2) if np.isfinite(t.quality) else None])
    return {"n": int(len(xyz)), "span": [round(float(v), 4) for v in span],
            "centre": [round(float(v), 3) for v in centre], "pos": _b64(q), "h": _b64(h8),
            "h_top": round(h_top, 1), "colour": colour, "trees": rows}


# The viewer: drag to rotate, shift- or right-drag to pan, wheel to zoom, double-click to reset.
# Sets el.dataset.points / .circles when drawn (the browser test reads them).
VIEWER_JS = r"""
function stemmapCloud(el, d){
  function b64(s){var b=atob(s),n=b.length,a=new Uint8Array(n);for(var i=0;i<n;i++)a[i]=b.charCodeAt(i);return a.buffer;}
  var cv=document.createElement('canvas'),ov=document.createElement('canvas');
  cv.className='gl';ov.className='ov';el.appendChild(cv);el.appendChild(ov);
  var gl=cv.getContext('webgl',{antialias:true,preserveDrawingBuffer:true});
  if(!gl){el.insertAdjacentHTML('beforeend','<p class="nogl">This browser cannot draw WebGL, so the 3D view is not shown.</p>');
    el.dataset.points=0;el.dataset.circles=0;return;}
  function sh(type,src){var s=gl.createShader(type);gl.shaderSource(s,src);gl.compileShader(s);
    if(!gl.getShaderParameter(s,gl.COMPILE_STATUS))throw new Error(gl.getShaderInfoLog(s));return s;}
  function prog(vs,fs){var p=gl.createProgram();gl.attachShader(p,sh(gl.VERTEX_SHADER,vs));
    gl.attachShader(p,sh(gl.FRAGMENT_SHADER,fs));gl.linkProgram(p);return p;}
  var pp=prog('attribute vec3 p;attribute float h;uniform mat4 m;uniform vec3 s;uniform float ps;varying vec3 c;'+
    'vec3 vir(float t){return vec3(0.2777,0.0054,0.3341)+t*(vec3(0.1051,1.4046,1.3846)+t*(vec3(-0.3309,0.2148,0.0951)'+
    '+t*(vec3(-4.6342,-5.7991,-19.3324)+t*(vec3(6.2283,14.1799,56.6906)+t*(vec3(4.7764,-13.7451,-65.3530)'+
    '+t*vec3(-5.4355,4.6459,26.3124))))));}'+
    'void main(){gl_Position=m*vec4((p-0.5)*s,1.0);gl_PointSize=ps;c=vir(h);}',
    'precision mediump float;varying vec3 c;void main(){gl_FragColor=vec4(c,1.0);}');
  var lp=prog('attribute vec3 p;uniform mat4 m;void main(){gl_Position=m*vec4(p,1.0);}',
    'precision mediump float;uniform vec4 col;void main(){gl_FragColor=col;}');
  var s=d.span,n=d.n,pos=gl.createBuffer(),hb=gl.createBuffer();
  gl.bindBuffer(gl.ARRAY_BUFFER,pos);gl.bufferData(gl.ARRAY_BUFFER,new Uint16Array(b64(d.pos)),gl.STATIC_DRAW);
  gl.bindBuffer(gl.ARRAY_BUFFER,hb);gl.bufferData(gl.ARRAY_BUFFER,new Uint8Array(b64(d.h)),gl.STATIC_DRAW);
  var ring=[],K=48;
  d.trees.forEach(function(t){for(var k=0;k<K;k++){var a=2*Math.PI*k/K,b=2*Math.PI*(k+1)/K;
    [t[3],t[3]*1.04+0.004].forEach(function(r){  // two rings: a line a little thicker than 1 px
      ring.push(t[0]+r*Math.cos(a),t[1]+r*Math.sin(a),t[2],t[0]+r*Math.cos(b),t[1]+r*Math.sin(b),t[2]);});}});
  // a scale: x, y and z axes of 10 m (5 m for small scenes) from the ground at the trees' centre
  var o=[0,0,-s[2]/2],L=Math.max(s[0],s[1])>30?10:5,tags=[],m=d.trees.length;
  if(m){o=[0,0,0];d.trees.forEach(function(t){o[0]+=t[0]/m;o[1]+=t[1]/m;o[2]+=(t[2]-1.3)/m;});}
  var box=[o[0],o[1],o[2],o[0]+L,o[1],o[2], o[0],o[1],o[2],o[0],o[1]+L,o[2], o[0],o[1],o[2],o[0],o[1],o[2]+L];
  tags=[[o[0]+L,o[1],o[2],'x '+L+' m'],[o[0],o[1]+L,o[2],'y '+L+' m'],[o[0],o[1],o[2]+L,'z '+L+' m']];
  function lines(v){var b=gl.createBuffer();gl.bindBuffer(gl.ARRAY_BUFFER,b);gl.bufferData(gl.ARRAY_BUFFER,new Float32Array(v),gl.STATIC_DRAW);return {b:b,n:v.length/3};}
  var rb=lines(ring),bb=lines(box);
  var R=Math.max(s[0],s[1],s[2]),home={yaw:-2.2,pitch:0.5,dist:1.5*R,c:[0,0,0]};
  if(d.trees.length>1){  // frame the trees rather than the whole scan
    var lo=[1e9,1e9,1e9],hi=[-1e9,-1e9,-1e9];d.trees.forEach(function(t){for(var i=0;i<3;i++){lo[i]=Math.min(lo[i],t[i]);hi[i]=Math.max(hi[i],t[i]);}});
    home.c=[(lo[0]+hi[0])/2,(lo[1]+hi[1])/2,(lo[2]+hi[2])/2+0.15*s[2]];home.dist=Math.max(1.6*Math.max(hi[0]-lo[0],hi[1]-lo[1],0.4*s[2]),5);}
  var cam=JSON.parse(JSON.stringify(home));
  function mul(a,b){var o=new Array(16);for(var c=0;c<4;c++)for(var r=0;r<4;r++){var v=0;for(var k=0;k<4;k++)v+=a[k*4+r]*b[c*4+k];o[c*4+r]=v;}return o;}
  function norm(v){var l=Math.hypot(v[0],v[1],v[2])||1;return [v[0]/l,v[1]/l,v[2]/l];}
  function cross(a,b){return [a[1]*b[2]-a[2]*b[1],a[2]*b[0]-a[0]*b[2],a[0]*b[1]-a[1]*b[0]];}
  function dot(a,b){return a[0]*b[0]+a[1]*b[1]+a[2]*b[2];}
  function basis(){var cp=Math.cos(cam.pitch),z=[cp*Math.cos(cam.yaw),cp*Math.sin(cam.yaw),Math.sin(cam.pitch)];
    var x=norm(cross([0,0,1],z));return {x:x,y:cross(z,x),z:z};}
  function matrix(){var B=basis(),e=[0,1,2].map(function(i){return cam.c[i]+cam.dist*B.z[i];});
    var V=[B.x[0],B.y[0],B.z[0],0,B.x[1],B.y[1],B.z[1],0,B.x[2],B.y[2],B.z[2],0,-dot(B.x,e),-dot(B.y,e),-dot(B.z,e),1];
    var f=1/Math.tan(Math.PI/8),a=cv.width/Math.max(cv.height,1),nr=cam.dist/100,fr=cam.dist*10;
    var P=[f/a,0,0,0,0,f,0,0,0,0,(fr+nr)/(nr-fr),-1,0,0,2*fr*nr/(nr-fr),0];return mul(P,V);}
  var queued=false;
  function draw(){queued=false;var dpr=window.devicePixelRatio||1,w=el.clientWidth,h=el.clientHeight;
    if(cv.width!==Math.round(w*dpr)||cv.height!==Math.round(h*dpr)){cv.width=ov.width=Math.round(w*dpr);cv.height=ov.height=Math.round(h*dpr);}
    gl.viewport(0,0,cv.width,cv.height);gl.clearColor(0.11,0.12,0.14,1);gl.clear(gl.COLOR_BUFFER_BIT|gl.DEPTH_BUFFER_BIT);
    gl.enable(gl.DEPTH_TEST);var M=matrix();
    gl.useProgram(pp);gl.uniformMatrix4fv(gl.getUniformLocation(pp,'m'),false,new Float32Array(M));
    gl.uniform3fv(gl.getUniformLocation(pp,'s'),s);gl.uniform1f(gl.getUniformLocation(pp,'ps'),Math.max(1,1.6*dpr));
    var ap=gl.getAttribLocation(pp,'p'),ah=gl.getAttribLocation(pp,'h');
    gl.bindBuffer(gl.ARRAY_BUFFER,pos);gl.enableVertexAttribArray(ap);gl.vertexAttribPointer(ap,3,gl.UNSIGNED_SHORT,true,6,0);
    gl.bindBuffer(gl.ARRAY_BUFFER,hb);gl.enableVertexAttribArray(ah);gl.vertexAttribPointer(ah,1,gl.UNSIGNED_BYTE,true,1,0);
    gl.drawArrays(gl.POINTS,0,n);gl.disableVertexAttribArray(ah);
    gl.useProgram(lp);gl.uniformMatrix4fv(gl.getUniformLocation(lp,'m'),false,new Float32Array(M));
    var al=gl.getAttribLocation(lp,'p'),cl=gl.getUniformLocation(lp,'col');gl.enableVertexAttribArray(al);
    gl.bindBuffer(gl.ARRAY_BUFFER,bb.b);gl.vertexAttribPointer(al,3,gl.FLOAT,false,0,0);gl.uniform4fv(cl,[0.8,0.82,0.86,1]);gl.drawArrays(gl.LINES,0,bb.n);
    gl.disable(gl.DEPTH_TEST);  // the circles stay visible through the bark points
    gl.bindBuffer(gl.ARRAY_BUFFER,rb.b);gl.vertexAttribPointer(al,3,gl.FLOAT,false,0,0);gl.uniform4fv(cl,[1,0.23,0.19,1]);gl.drawArrays(gl.LINES,0,rb.n);
    var c2=ov.getContext('2d');c2.clearRect(0,0,ov.width,ov.height);
    function scr(p){var q=[0,0,0,0];for(var r=0;r<4;r++)q[r]=M[r]*p[0]+M[4+r]*p[1]+M[8+r]*p[2]+M[12+r];
      return q[3]>0?[(q[0]/q[3]+1)/2*ov.width,(1-q[1]/q[3])/2*ov.height]:null;}
    c2.font=(11*dpr)+'px system-ui,sans-serif';c2.fillStyle='#c9ced6';c2.textAlign='left';
    tags.forEach(function(t){var p=scr(t);if(p)c2.fillText(t[3],p[0]+4*dpr,p[1]);});
    if(el.dataset.labels!=='off'){c2.font=(11*dpr)+'px system-ui,sans-serif';c2.textAlign='center';c2.lineWidth=3*dpr;
      c2.strokeStyle='rgba(0,0,0,0.75)';c2.fillStyle='#fff';
      d.trees.forEach(function(t){var p=scr([t[0],t[1],t[2]+Math.max(0.3,2*t[3])]);
        if(p){c2.strokeText(t[4],p[0],p[1]);c2.fillText(t[4],p[0],p[1]);}});}
    el.dataset.points=n;el.dataset.circles=d.trees.length;}
  function redraw(){if(!queued){queued=true;requestAnimationFrame(draw);}}
  var drag=null;
  cv.addEventListener('contextmenu',function(e){e.preventDefault();});
  cv.addEventListener('pointerdown',function(e){drag={x:e.clientX,y:e.clientY,pan:e.shiftKey||e.button===2};cv.setPointerCapture(e.pointerId);});
  cv.addEventListener('pointerup',function(){drag=null;});
  cv.addEventListener('pointermove',function(e){if(!drag)return;var dx=e.clientX-drag.x,dy=e.clientY-drag.y;drag.x=e.clientX;drag.y=e.clientY;
    if(drag.pan){var B=basis(),k=cam.dist/el.clientHeight*0.8;for(var i=0;i<3;i++)cam.c[i]-=k*(dx*B.x[i]-dy*B.y[i]);}
    else{cam.yaw-=dx*0.008;cam.pitch=Math.max(-1.55,Math.min(1.55,cam.pitch+dy*0.008));}redraw();});
  cv.addEventListener('wheel',function(e){e.preventDefault();cam.dist*=Math.exp(e.deltaY*0.001);redraw();},{passive:false});
  cv.addEventListener('dblclick',function(){cam=JSON.parse(JSON.stringify(home));redraw();});
  el.stemmapRedraw=redraw;window.addEventListener('resize',redraw);draw();
}
"""
