within;
package MyArms "An example package of one's own: a two-link arm with an elastic shoulder (see ../../README.md)"
end MyArms;
