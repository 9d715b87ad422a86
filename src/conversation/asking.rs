//! Which yes/no question best tells the remaining candidates apart: the expected information
//! gain of asking whether a thing is visible, over the current posterior.
//!
//! With p the posterior over a scan's views and q(v) the probability that the thing is
//! visible from v (the calibration's visibility curve, [`super::calibration`]):
//!
//! ```text
//! p_yes = Σ_v p(v) q(v)
//! p(v | yes) = p(v) q(v) / p_yes        p(v | no) = p(v) (1 − q(v)) / (1 − p_yes)
//! gain = H(p) − [p_yes H(p | yes) + (1 − p_yes) H(p | no)]      (bits)
//! ```
//!
//! which is the mutual information between the answer and the view. When the answer is
//! ambiguous between rooms, the question that separates rooms is what helps the person, so
//! the gain is taken over the room posterior instead (the views' masses summed per room; a
//! view without a room is a room of its own). Pure arithmetic: nothing here encodes or reads.

/// The expected information gain, in bits, of asking about a thing visible from view v with
/// probability `q[v]`, over the posterior `p` (over views, or over the views' rooms when
/// `rooms` gives each view's room index); and p_yes.
pub fn expected_gain(p: &[f64], q: &[f64], rooms: Option<&[usize]>) -> (f64, f64) {
    let p_yes: f64 = p.iter().zip(q).map(|(p, q)| p * q).sum();
    let (yes, no): (Vec<f64>, Vec<f64>) =
        p.iter().zip(q).map(|(p, q)| (p * q, p * (1.0 - q))).unzip();
    let grouped = |w: &[f64]| -> Vec<f64> {
        match rooms {
            None => w.to_vec(),
            Some(rooms) => {
                let n = rooms.iter().max().map_or(0, |m| m + 1);
                let mut out = vec![0.0; n];
                for (room, x) in rooms.iter().zip(w) {
                    out[*room] += x;
                }
                out
            }
        }
    };
    // p_yes·H(p | yes) + p_no·H(p | no) = E(p·q) + E(p·(1 − q)) − H(p_yes), with E the
    // Σ −w log w of unnormalised masses.
    let prior = entropy(&grouped(p));
    let expected_after =
        entropy(&grouped(&yes)) + entropy(&grouped(&no)) - binary_entropy_mass(p_yes);
    let gain = prior - expected_after;
    (gain.max(0.0), p_yes)
}

/// Σ −w log₂ w over masses w (0 log 0 = 0); for a distribution, its entropy.
pub fn entropy(w: &[f64]) -> f64 {
    w.iter().filter(|&&x| x > 0.0).map(|&x| -x * x.log2()).sum()
}

/// −a log₂ a − (1 − a) log₂ (1 − a), the entropy of the answer itself.
fn binary_entropy_mass(a: f64) -> f64 {
    entropy(&[a, 1.0 - a])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The gain by its definition: the entropies of the normalised posteriors.
    fn by_definition(p: &[f64], q: &[f64]) -> f64 {
        let p_yes: f64 = p.iter().zip(q).map(|(p, q)| p * q).sum();
        let yes: Vec<f64> = p.iter().zip(q).map(|(p, q)| p * q / p_yes).collect();
        let no: Vec<f64> = p
            .iter()
            .zip(q)
            .map(|(p, q)| p * (1.0 - q) / (1.0 - p_yes))
            .collect();
        entropy(p) - (p_yes * entropy(&yes) + (1.0 - p_yes) * entropy(&no))
    }

    #[test]
    fn the_gain_is_the_drop_in_entropy_expected_over_the_answers() {
        let p = [0.4, 0.3, 0.2, 0.1];
        for q in [
            [0.9, 0.1, 0.5, 0.2],
            [0.5, 0.5, 0.5, 0.5],
            [0.99, 0.01, 0.99, 0.01],
        ] {
            let (gain, p_yes) = expected_gain(&p, &q, None);
            assert!((gain - by_definition(&p, &q)).abs() < 1e-12, "{q:?}");
            assert!((p_yes - p.iter().zip(&q).map(|(p, q)| p * q).sum::<f64>()).abs() < 1e-15);
        }
        // A thing visible everywhere alike tells nothing; one that splits the mass in half
        // with certainty tells one bit.
        assert!(expected_gain(&p, &[0.5; 4], None).0 < 1e-12);
        let (one_bit, _) = expected_gain(&[0.25; 4], &[1.0, 1.0, 0.0, 0.0], None);
        assert!((one_bit - 1.0).abs() < 1e-12);
    }

    #[test]
    fn over_rooms_a_question_inside_one_room_tells_nothing() {
        // Views 0, 1 in room 0; views 2, 3 in room 1.
        let p = [0.25; 4];
        let rooms = [0, 0, 1, 1];
        let (within, _) = expected_gain(&p, &[1.0, 0.0, 1.0, 0.0], Some(&rooms));
        assert!(within < 1e-12, "{within}");
        let (between, _) = expected_gain(&p, &[1.0, 1.0, 0.0, 0.0], Some(&rooms));
        assert!((between - 1.0).abs() < 1e-12);
        let (views, _) = expected_gain(&p, &[1.0, 0.0, 1.0, 0.0], None);
        assert!((views - 1.0).abs() < 1e-12, "over views it splits in half");
    }
}
