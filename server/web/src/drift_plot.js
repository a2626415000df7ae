// The drift plot: error against distance travelled, per run. Predicted error is the 1-sigma
// position uncertainty sqrt(Cxx + Cyy + Czz) of the accumulated pose covariance
// (002_520b8a1c6b683a35.txt, Eq. 7; covariance order x, y, z, rx, ry, rz); measured error is
// plotted where the run has ground truth or control points.

// Points {distance_m, sigma_position_m, measured_error_m} from a run's trajectory: distance is
// the summed translation between consecutive poses, as the server's drift statistics use.
export function driftSeriesFromTrajectory(poses, drift) {
  const points = [];
  let distance = 0;
  let prev = null;
  for (const pose of poses) {
    const T = Array.isArray(pose.T_W_S[0]) ? pose.T_W_S.flat() : pose.T_W_S;
    const p = [T[3], T[7], T[11]];
    if (prev) distance += Math.hypot(p[0] - prev[0], p[1] - prev[1], p[2] - prev[2]);
    prev = p;
    let sigma = null;
    if (pose.covariance) {
      const C = Array.isArray(pose.covariance[0]) ? pose.covariance.flat() : pose.covariance;
      sigma = Math.sqrt(Math.max(0, C[0] + C[7] + C[14]));
    }
    points.push({ distance_m: distance, sigma_position_m: sigma, measured_error_m: null });
  }
  if (points.length && drift && drift.measured_error_m != null) {
    points[points.length - 1].measured_error_m = drift.measured_error_m;
  }
  return { points };
}

// Draws every run's series on the canvas; returns the number of plotted points (the e2e test
// reads it from the canvas's data-points attribute).
export function drawDriftPlot(canvas, runs) {
  const ctx = canvas.getContext('2d');
  const W = canvas.width, H = canvas.height;
  const left = 46, right = 10, top = 10, bottom = 30;
  ctx.clearRect(0, 0, W, H);
  ctx.fillStyle = '#0f1115';
  ctx.fillRect(0, 0, W, H);

  let maxD = 0, maxE = 0;
  for (const run of runs) {
    for (const p of run.points) {
      maxD = Math.max(maxD, p.distance_m);
      if (p.sigma_position_m != null) maxE = Math.max(maxE, p.sigma_position_m);
      if (p.measured_error_m != null) maxE = Math.max(maxE, p.measured_error_m);
    }
  }
  maxD = maxD > 0 ? maxD * 1.05 : 1;
  maxE = maxE > 0 ? maxE * 1.1 : 0.01;
  const x = (d) => left + (d / maxD) * (W - left - right);
  const y = (e) => H - bottom - (e / maxE) * (H - top - bottom);

  ctx.strokeStyle = '#3a414d';
  ctx.fillStyle = '#8a96a8';
  ctx.font = '10px system-ui, sans-serif';
  ctx.beginPath();
  ctx.moveTo(left, top);
  ctx.lineTo(left, H - bottom);
  ctx.lineTo(W - right, H - bottom);
  ctx.stroke();
  ctx.fillText(`${maxD.toFixed(1)} m`, W - right - 40, H - bottom + 14);
  ctx.fillText('distance travelled', left + 60, H - 4);
  ctx.fillText(`${maxE.toFixed(3)} m`, 2, top + 8);
  ctx.fillText('0', left - 10, H - bottom);

  let plotted = 0;
  for (const run of runs) {
    ctx.strokeStyle = run.colour;
    ctx.fillStyle = run.colour;
    ctx.beginPath();
    let started = false;
    for (const p of run.points) {
      if (p.sigma_position_m == null) continue;
      if (!started) ctx.moveTo(x(p.distance_m), y(p.sigma_position_m));
      else ctx.lineTo(x(p.distance_m), y(p.sigma_position_m));
      started = true;
      ++plotted;
    }
    ctx.stroke();
    for (const p of run.points) {
      if (p.measured_error_m == null) continue;
      ctx.fillRect(x(p.distance_m) - 2, y(p.measured_error_m) - 2, 5, 5);
      ++plotted;
    }
  }
  ctx.fillStyle = '#8a96a8';
  ctx.fillText('line: predicted 1σ, squares: measured', left + 6, top + 10);
  return plotted;
}
